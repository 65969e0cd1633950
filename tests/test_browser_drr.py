"""The page's DRR mode in headless Chromium: a CT in Hounsfield units uploaded with "CT numbers
(HU)" checked can be shown as a physical radiograph (I/I0 at a beam energy), a volume without
CT numbers cannot; every new control has a name."""

import io
from urllib.parse import parse_qs, urlsplit

import numpy as np
import pytest
from PIL import Image

from fvr_numba.testing import phantoms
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
    return live_server("browser_drr", demo=False)


def head_ct():
    """A CT-like head in HU: soft tissue in a bone shell (phantoms.ct_box), an air sinus, a dense
    rod and a water-filled ventricle, so the radiograph has something to show."""
    shape = (48, 56, 52)
    v = phantoms.ct_box(shape, seed=3)
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in shape], indexing="ij")
    v[((x - 0.2) ** 2 + (y + 0.35) ** 2 + (z - 0.1) ** 2) < 0.12**2] = -1000.0  # a sinus
    v[(np.hypot(x + 0.05, y - 0.3) < 0.07) & (np.abs(z) < 0.55)] = 1500.0  # a rod of bone
    v[((x + 0.15) / 0.2) ** 2 + (y / 0.1) ** 2 + (z / 0.25) ** 2 < 1] = 0.0  # a ventricle
    return v.astype(np.int16)


def _full_frame_after(pg, n, what):
    full_frame_after(pg, n, what, 30)


def _window_of(url):
    return parse_qs(urlsplit(url).query).get("window", [None])[0]


def _last_view(views):
    return [u for u, _ in views if "/view.png" in u][-1]


def _check_drr_window(pg, views, auto_frame):
    """The DRR's automatic window: asked for (window=auto), the server's shown on the page; a
    manual one starts there, is in I/I0 units (0 < lo < hi <= 1) and slides on the log scale."""
    url = _last_view(views)
    assert _window_of(url) == "auto", url
    lo, hi = map(float, [w for u, w in views if u == url][-1].split(","))
    assert 0 < lo < hi <= 1, (lo, hi)
    note = pg.locator("#win-note")
    assert "window (I/I0)" in note.inner_text() and "automatic" in note.inner_text()
    assert float(note.get_attribute("data-lo")) == pytest.approx(lo) and float(note.get_attribute("data-hi")) == hi
    assert pg.locator("#level-out").inner_text() == "auto"
    # a radiograph: air black, the most attenuated rays white, the rest in between
    assert np.percentile(auto_frame, 2) < 40 and np.percentile(auto_frame, 99.5) > 200, np.percentile(
        auto_frame, [2, 99.5]
    )

    n = frames(pg)
    pg.locator("#win-auto").uncheck()  # the manual window starts at the automatic one
    _full_frame_after(pg, n, "the manual window's frame")
    mlo, mhi = map(float, _window_of(_last_view(views)).split(","))
    assert mlo == pytest.approx(lo, rel=0.03) and mhi == pytest.approx(hi, rel=0.03), (mlo, mhi, lo, hi)
    assert np.abs(frame_grey(pg) - auto_frame).mean() < 2
    assert "automatic" not in note.inner_text() and "window (I/I0)" in note.inner_text()
    assert pg.locator("#width-out").inner_text().startswith("×")
    n = frames(pg)
    pg.locator("#level").fill("250")  # a lower level: darker I/I0, on the log scale
    _full_frame_after(pg, n, "a lower level")
    llo, lhi = map(float, _window_of(_last_view(views)).split(","))
    assert 0 < llo < lhi <= 1 and lhi < mhi and lhi / llo == pytest.approx(mhi / mlo, rel=0.05), (llo, lhi, mlo, mhi)
    assert float(note.get_attribute("data-lo")) == pytest.approx(llo, rel=1e-5)
    assert np.abs(frame_grey(pg) - auto_frame).mean() > 3, "the level did not change the picture"
    n = frames(pg)
    pg.locator("#win-auto").check()
    _full_frame_after(pg, n, "the automatic window again")
    assert _window_of(_last_view(views)) == "auto"


def test_drr_mode(server, tmp_path):
    ct = tmp_path / "head_hu.npy"
    np.save(ct, head_ct())
    with open_page(playwright_api, server.url + "/") as pg:
        views = []  # (URL, X-FVR-Window) of the view responses, in order
        pg.on("response", lambda r: views.append((r.url, r.headers.get("x-fvr-window"))) if "/view." in r.url else None)
        assert pg.locator("#drr").is_disabled()  # nothing of CT numbers yet
        pg.locator("#up-hu").check()
        pg.fill("#up-spacing", "1.5,1.5,1.5")  # about 8 cm of tissue: I/I0 ~ 0.2 through the middle
        pg.set_input_files("#file", str(ct))
        wait_for(lambda: "Ready" in pg.locator("#up-status").inner_text(), 120, "upload and preparation")
        wait_for(lambda: "head_hu.npy" in pg.locator("#vol-title").inner_text(), 30, "the volume to be shown")
        assert "HU" in pg.locator("#volumes li.active .vmeta").inner_text()
        _full_frame_after(pg, 0, "a full frame")
        assert pg.locator("#drr").is_enabled() and pg.locator("#drr-kev").is_disabled()
        line = frame_grey(pg)

        n = frames(pg)
        pg.locator("#drr").check()
        _full_frame_after(pg, n, "the DRR frame")
        assert pg.locator("#mode-badge").inner_text().lower() == "drr · 60 kev"
        wait_for(lambda: "0.02059 /mm at 60 keV" in pg.locator("#drr-note").inner_text(), 10, "mu water")
        assert pg.locator("#drr-kev").is_enabled()
        for off in ("#xray", "#depth", "#ambient"):
            assert pg.locator(off).is_disabled(), off
        assert np.abs(frame_grey(pg) - line).mean() > 3, "the DRR looks like the line integral"
        n = frames(pg)
        pg.locator("#v-front").click()
        _full_frame_after(pg, n, "the DRR from the front")
        d60 = frame_grey(pg)
        save_shot(pg, "screenshot_drr.png")
        assert not unlabeled_controls(pg)
        _check_drr_window(pg, views, d60)

        lo60 = float(pg.locator("#win-note").get_attribute("data-lo"))
        n = frames(pg)
        pg.fill("#drr-kev", "120")
        _full_frame_after(pg, n, "the DRR at 120 keV")
        wait_for(lambda: "at 120 keV" in pg.locator("#drr-note").inner_text(), 10, "mu water at 120 keV")
        assert pg.locator("#mode-badge").inner_text().lower() == "drr · 120 kev"
        # less attenuation: the most attenuated rays pass more (the window's lo rises) and the
        # log image over its automatic window, -mu P scaled by mu, looks the same
        lo120 = float(pg.locator("#win-note").get_attribute("data-lo"))
        assert lo120 > lo60 * 1.2, (lo60, lo120)
        assert np.abs(frame_grey(pg) - d60).mean() < 3

        with pg.expect_download() as dl:
            pg.locator("#save-npy").click()
        arr = np.load(dl.value.path(), allow_pickle=False)
        assert arr.dtype == np.float32 and arr.ndim == 2 and 0 < arr.min() < 0.9 and arr.max() <= 1.0

        n = frames(pg)
        pg.locator("#drr").uncheck()
        _full_frame_after(pg, n, "the line-integral frame again")
        assert pg.locator("#mode-badge").inner_text().lower() == "line integral" and pg.locator("#xray").is_enabled()

        # a volume without CT numbers arrives while DRR is on, with a manual window: DRR turns
        # off and cannot be chosen, the window is automatic again (in line-integral units)
        n = frames(pg)
        pg.locator("#drr").check()
        _full_frame_after(pg, n, "the DRR again")
        n = frames(pg)
        pg.locator("#win-auto").uncheck()
        _full_frame_after(pg, n, "the DRR with a manual window")
        assert "I/I0" in pg.locator("#win-note").inner_text()
        plain = tmp_path / "plain.npy"
        np.save(plain, (head_ct() + 1000).astype(np.uint16))
        pg.locator("#up-hu").uncheck()
        pg.set_input_files("#file", str(plain))
        wait_for(
            lambda: (
                "plain.npy" in pg.locator("#vol-title").inner_text()
                and "Ready" in pg.locator("#up-status").inner_text()
            ),
            120,
            "the plain volume",
        )
        assert pg.locator("#drr").is_disabled() and not pg.locator("#drr").is_checked()
        assert "CT numbers" in pg.locator("#drr-note").inner_text()
        assert pg.locator("#mode-badge").inner_text().lower() == "line integral"
        assert pg.locator("#win-auto").is_checked() and pg.locator("#level").is_disabled()
        wait_for(lambda: "automatic" in pg.locator("#win-note").inner_text(), 30, "the automatic window")
        assert "I/I0" not in pg.locator("#win-note").inner_text()
        assert _window_of(_last_view(views)) is None  # line integrals: the server's default, auto
        assert not pg.problems, pg.problems


def _png_of(pg, views):
    """The bytes of the last full frame (its URL fetched again by the page: the browser's cache
    or the server's frame cache answer with what was shown)."""
    url = [u for u, _ in views if "/view.png" in u][-1]
    js = "async (u) => Array.from(new Uint8Array(await (await fetch(u)).arrayBuffer()))"
    return bytes(pg.evaluate(js, url))


def _q(url):
    return {k: v[0] for k, v in parse_qs(urlsplit(url).query).items()}


def _drag(pg, dx=60, dy=25, steps=8):
    b = pg.locator("#viewport").bounding_box()
    x, y = b["x"] + b["width"] / 2, b["y"] + b["height"] / 2
    pg.mouse.move(x, y)
    pg.mouse.down()
    pg.mouse.move(x + dx, y + dy, steps=steps)
    pg.mouse.up()


def test_voxel_model_control(server, tmp_path):
    """The Display panel's "Object" (model=): band-limited by default (no parameter); voxel on a
    DRR sends model=voxel on the full frame on release and never on the previews while dragging,
    and changes the image; usable for the line integral too; disabled with a light or a depth cue
    (and then not sent: no 422), back when they are off."""
    ct = tmp_path / "model_hu.npy"
    np.save(ct, head_ct()[:, 4:-4])  # its own volume (another id than test_drr_mode's)
    with open_page(playwright_api, server.url + "/") as pg:
        views = []  # (URL, status) of the view responses, in order
        pg.on("response", lambda r: views.append((r.url, r.status)) if "/view." in r.url else None)
        pg.locator("#up-hu").check()
        pg.fill("#up-spacing", "1.5,1.5,1.5")
        pg.set_input_files("#file", str(ct))
        wait_for(lambda: "Ready" in pg.locator("#up-status").inner_text(), 120, "upload and preparation")
        wait_for(lambda: "model_hu.npy" in pg.locator("#vol-title").inner_text(), 30, "the volume to be shown")
        _full_frame_after(pg, 0, "a full frame")
        # the shading part first (its arrival asks for a frame by itself)
        wait_for(lambda: "disabled" not in (pg.locator("#lights").get_attribute("class") or ""), 120, "the lights")
        sel = pg.locator("#model")
        assert sel.is_visible() and sel.is_enabled() and sel.input_value() == "bandlimited"
        assert "70× the time" in pg.locator("#model-note").inner_text()
        n = frames(pg)
        pg.locator("#drr").check()
        _full_frame_after(pg, n, "the DRR")
        n = frames(pg)
        pg.locator("#v-front").click()  # face-on to the cut faces: the band-limited DRR rings there
        _full_frame_after(pg, n, "the DRR from the front")
        assert "model" not in _q(views[-1][0]) and pg.locator("#frame").get_attribute("data-model") == "bandlimited"
        band = _png_of(pg, views)

        n = frames(pg)
        sel.select_option("voxel")
        _full_frame_after(pg, n, "the voxel DRR")
        q = _q(views[-1][0])
        assert "/view.png" in views[-1][0] and q["model"] == "voxel" and q["mode"] == "drr", q
        assert pg.locator("#mode-badge").inner_text().lower() == "drr · 60 kev · voxel"
        assert "0.5 s" in pg.locator("#model-note").inner_text()
        vox = _png_of(pg, views)
        assert vox != band, "the voxel model's frame is the band-limited one"
        grey_band = np.asarray(Image.open(io.BytesIO(band)).convert("L"), dtype=float)
        grey_vox = np.asarray(Image.open(io.BytesIO(vox)).convert("L"), dtype=float)
        assert grey_band.shape == grey_vox.shape and np.abs(grey_vox - grey_band).max() > 8

        # dragging: previews band-limited (no model=), the full frame on release with it
        n, before = frames(pg), len(views)
        _drag(pg)
        _full_frame_after(pg, n, "the frame on release")
        previews = [_q(u) for u, _ in views[before:] if "/view.jpg" in u]
        full = [_q(u) for u, _ in views[before:] if "/view.png" in u]
        assert previews and all(p.get("preview") == "true" and "model" not in p for p in previews), views[before:]
        assert full and full[-1]["model"] == "voxel" and "preview" not in full[-1], views[before:]
        assert pg.locator("#frame").get_attribute("data-model") == "voxel"
        save_shot(pg, "screenshot_model.png")

        # the line integral with the voxel model
        n = frames(pg)
        pg.locator("#drr").uncheck()
        _full_frame_after(pg, n, "the voxel line integral")
        q = _q(views[-1][0])
        assert q["model"] == "voxel" and "mode" not in q, q
        assert pg.locator("#mode-badge").inner_text().lower() == "line integral · voxel"

        # a light: the server refuses a model with it, so the page disables the control and sends none
        n = frames(pg)
        pg.locator(".light input[type=checkbox]").first.check()
        _full_frame_after(pg, n, "the lit frame")
        q = _q(views[-1][0])
        assert "lights" in q and "model" not in q, q
        assert sel.is_disabled() and sel.input_value() == "voxel"  # the choice is kept for later
        assert "lights" in sel.get_attribute("title") and "lights" in pg.locator("#model-note").inner_text()
        assert pg.locator("#mode-badge").inner_text().lower() == "lit"
        n = frames(pg)
        pg.locator(".light input[type=checkbox]").first.uncheck()
        _full_frame_after(pg, n, "unlit again")
        assert sel.is_enabled() and _q(views[-1][0])["model"] == "voxel"
        n = frames(pg)
        pg.locator("#depth").fill("0.5")  # a depth cue: the same
        _full_frame_after(pg, n, "the depth-cued frame")
        q = _q(views[-1][0])
        assert q["depth_cue"] == "0.50" and "model" not in q, q
        assert sel.is_disabled() and "depth cue" in pg.locator("#model-note").inner_text()
        assert all(s == 200 for _, s in views), [v for v in views if v[1] != 200]
        assert not unlabeled_controls(pg)
        assert not pg.problems, pg.problems
