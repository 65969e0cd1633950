"""Zoom, pan and the scale bar on the page, in a real headless Chromium (Debian's) via Playwright;
and the CThead (../shared/data, 1 x 1 x 2 mm voxels; averaged to 2 x 2 x 4 mm unless screenshots
are saved for the docs) uploaded as a .nrrd, shown from the front with its physical proportions.  Screenshots go to ``FVR_SCREENSHOT_DIR`` when set (``docs/``
for the README); none are taken otherwise.
"""

import io
import math
import tarfile
import time

import httpx
import numpy as np
import pytest
from PIL import Image

from fvr_numba.testing import config
from fvr_numba.testing.browser import (
    frames,
    full_frame_after,
    open_page,
    require_chromium,
    save_shot,
    wait_for,
)

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]

SHARED = config.shared_data()
CTHEAD = SHARED / "cthead_stanford_256x256x113_uint16be_slices.tar.gz"

playwright_api = require_chromium()


@pytest.fixture(scope="module")
def server(live_server):
    return live_server("browser-geo")


@pytest.fixture(scope="module")
def page(server):
    with open_page(playwright_api, server.url + "/") as pg:
        yield pg


def _ctrl_drag(pg, x, y, dx, dy, steps):
    """Drag with Ctrl held (the page's pan) from (x, y) by (dx, dy) per step."""
    pg.keyboard.down("Control")
    pg.mouse.move(x, y)
    pg.mouse.down()
    for i in range(1, steps + 1):
        pg.mouse.move(x + dx * i, y + dy * i)
        time.sleep(0.02)
    pg.mouse.up()
    pg.keyboard.up("Control")


def _full_frame_after(pg, n, what):
    full_frame_after(pg, n, what, 30)


def _geom(pg):
    g = pg.locator("#geom")
    return {k: float(g.get_attribute(f"data-{k}")) for k in ("zoom", "pixel-size", "cu", "cv")}


def _scalebar(pg):
    sb = pg.locator("#scalebar")
    assert sb.is_visible(), "the scale bar is not shown"
    return {
        "mm": float(sb.get_attribute("data-mm")),
        "px": float(sb.get_attribute("data-px")),
        "mm_per_px": float(sb.get_attribute("data-mm-per-px")),
        "label": pg.locator("#scalebar-label").inner_text(),
        "width": pg.locator("#scalebar-bar").bounding_box()["width"],
    }


def _check_scalebar(pg, diag_mm):
    sb = _scalebar(pg)
    k = math.floor(math.log10(sb["mm"]))
    assert round(sb["mm"] / 10**k, 6) in (1, 2, 5, 10), sb  # a round length
    assert 40 <= sb["px"] <= 260 and abs(sb["width"] - sb["px"]) <= 1.5, sb
    assert sb["label"].replace(" ", "") in (f"{sb['mm']:g}mm", f"{sb['mm'] / 10:g}cm", f"{sb['mm'] * 1000:g}µm"), sb
    # mm per screen pixel from the server's X-FVR-Pixel-Size is the diagonal over (zoom x frame width)
    frame_w = pg.locator("#frame").bounding_box()["width"]
    z = _geom(pg)["zoom"]
    assert sb["mm_per_px"] == pytest.approx(diag_mm / (z * frame_w), rel=0.03), (sb, z, frame_w)
    return sb


def _viewport_png(pg):
    return np.asarray(Image.open(io.BytesIO(pg.locator("#viewport").screenshot())).convert("L"), dtype=float)


def _diag(rec):
    return math.sqrt(sum((n * s) ** 2 for n, s in zip(rec["shape"], rec["spacing"])))


def _pointer(pg, kind, pid, x, y):
    pg.evaluate(
        """([kind, pid, x, y]) => document.getElementById('viewport').dispatchEvent(new PointerEvent(kind,
        {pointerId: pid, pointerType: 'touch', isPrimary: pid === 1, clientX: x, clientY: y, bubbles: true,
         cancelable: true, buttons: kind === 'pointerup' ? 0 : 1}))""",
        [kind, pid, x, y],
    )


def test_wheel_pinch_pan_and_scale_bar_on_the_demo(page, server):
    wait_for(lambda: frames(page) >= 1, 60, "the first frame")
    wait_for(lambda: "headsq" in page.locator("#vol-title").inner_text(), 30, "the demo")
    rec = httpx.get(server.url + f"/api/volumes/{httpx.get(server.url + '/api/health').json()['demo']}").json()
    diag = _diag(rec)
    assert "3.2×3.2 mm" in page.locator("#vol-title").inner_text()
    page.locator("#v-front").click()
    _full_frame_after(page, 0, "the front view")
    sb0 = _check_scalebar(page, diag)
    g0 = _geom(page)
    img0 = _viewport_png(page)

    # the wheel zooms about the cursor: at the frame's centre the pan stays 0
    box = page.locator("#frame").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    n = frames(page)
    page.mouse.move(cx, cy)
    page.mouse.wheel(0, -300)
    _full_frame_after(page, n, "a frame after the wheel")
    g1 = _geom(page)
    assert g1["zoom"] > 1.3 * g0["zoom"] and abs(g1["cu"]) < 1e-6 and abs(g1["cv"]) < 1e-6, (g0, g1)
    sb1 = _check_scalebar(page, diag)
    assert sb1["mm_per_px"] == pytest.approx(sb0["mm_per_px"] * g0["zoom"] / g1["zoom"], rel=0.02)
    assert np.abs(_viewport_png(page) - img0).mean() > 1.0, "zooming did not change the image"

    # zooming about a point off the centre keeps that point where it is: the window pans toward it
    n = frames(page)
    page.mouse.move(cx + 100, cy - 60)
    page.mouse.wheel(0, -200)
    _full_frame_after(page, n, "a frame after the off-centre wheel")
    g2 = _geom(page)
    assert g2["cu"] > 0 and g2["cv"] < 0, g2

    # ctrl-drag pans: the picture follows the pointer (window centre moves the other way), by mm per pixel
    n = frames(page)
    before = _geom(page)
    angles0 = page.locator("#angles").inner_text()
    mmpp = _scalebar(page)["mm_per_px"]
    img1 = _viewport_png(page)
    _ctrl_drag(page, cx, cy, 10, 5, 8)
    _full_frame_after(page, n, "a frame after the pan")
    after = _geom(page)
    assert after["cu"] - before["cu"] == pytest.approx(-80 * mmpp, rel=0.05)
    assert after["cv"] - before["cv"] == pytest.approx(-40 * mmpp, rel=0.05)
    assert after["zoom"] == before["zoom"]
    assert np.abs(_viewport_png(page) - img1).mean() > 1.0, "panning did not change the image"
    assert page.locator("#angles").inner_text() == angles0  # a pan does not rotate

    # two pointers pinch: spreading them apart zooms in
    n = frames(page)
    z = _geom(page)["zoom"]
    _pointer(page, "pointerdown", 1, cx - 40, cy)
    _pointer(page, "pointerdown", 2, cx + 40, cy)
    for i in range(1, 6):
        _pointer(page, "pointermove", 1, cx - 40 - 8 * i, cy)
        _pointer(page, "pointermove", 2, cx + 40 + 8 * i, cy)
    _pointer(page, "pointerup", 1, cx - 80, cy)
    _pointer(page, "pointerup", 2, cx + 80, cy)
    _full_frame_after(page, n, "a frame after the pinch")
    assert _geom(page)["zoom"] == pytest.approx(min(8.0, z * 2.0), rel=0.05)
    _check_scalebar(page, diag)

    # double-click fits again
    n = frames(page)
    page.locator("#viewport").dblclick()
    _full_frame_after(page, n, "a frame after the double-click")
    g = _geom(page)
    assert g["zoom"] == pytest.approx(1.15) and g["cu"] == 0 and g["cv"] == 0
    assert not page.problems, page.problems


@pytest.mark.skipif(not CTHEAD.is_file(), reason=f"{CTHEAD} not found (../shared/data)")
def test_cthead_with_its_spacing_looks_like_a_head(page, server, tmp_path):
    # the Stanford CThead: 113 slices of 256 x 256 big-endian uint16, slice 1 the top of the skull,
    # 1 x 1 x 2 mm voxels; a single NRRD with its spacing in the header
    with tarfile.open(CTHEAD) as t:
        body = b"".join(t.extractfile(f"CThead/CThead.{i}").read() for i in range(1, 114))
    assert len(body) == 113 * 256 * 256 * 2
    # 2 x 2 x 2 voxels averaged (2 x 2 x 4 mm; an eighth of the preparation), except for the
    # docs' screenshot (FVR_SCREENSHOT_DIR set): the proportions are the same
    k = 1 if config.screenshot_dir() else 2
    vol = np.frombuffer(body, ">u2").reshape(113, 256, 256)
    if k == 2:
        vol = vol[:112].reshape(56, 2, 128, 2, 128, 2).mean(axis=(1, 3, 5)).round().astype(">u2")
    nz, ny, nx = vol.shape
    nrrd = tmp_path / "cthead.nrrd"
    nrrd.write_bytes(
        f"NRRD0004\ntype: ushort\ndimension: 3\nsizes: {nx} {ny} {nz}\nendian: big\nencoding: raw\n"
        f"spacings: {k} {k} {2 * k}\n\n".encode()
        + vol.tobytes()
    )

    page.locator("#up-shading").uncheck()  # shading doubles the preparation: not needed here
    page.set_input_files("#file", str(nrrd))
    wait_for(lambda: "Ready: cthead.nrrd" in page.locator("#up-status").inner_text(), 240, "upload and preparation")
    # the title says "cthead.nrrd · preparing" until the page has the ready record, then its voxel size
    wait_for(lambda: " mm" in page.locator("#vol-title").inner_text(), 30, "the CThead's voxel size in the title")
    assert "cthead.nrrd" in page.locator("#vol-title").inner_text()
    assert f"{2 * k}×{k}×{k} mm" in page.locator("#vol-title").inner_text()
    vid = page.locator("#volumes li.active").get_attribute("data-id")
    rec = httpx.get(server.url + f"/api/volumes/{vid}").json()
    assert rec["spacing"] == [2.0 * k, k, k] and rec["shape"] == [nz, ny, nx]
    diag = _diag(rec)

    n = frames(page)
    page.locator("#v-front").click()
    _full_frame_after(page, n, "the front view")
    angles = page.locator("#angles")
    az, el, roll = (float(angles.get_attribute(f"data-{k}")) for k in ("azimuth", "elevation", "roll"))
    _check_scalebar(page, diag)

    # proportions: the head is about 226 mm tall (113 slices x 2 mm; 56 x 4 averaged) and ~150 mm wide from the front
    r = httpx.get(
        server.url + f"/api/volumes/{vid}/view.png",
        params={"azimuth": az, "elevation": el, "roll": roll, "size": 320, "pixel_size": 1.0},
    )
    img = np.asarray(Image.open(io.BytesIO(r.content)), dtype=float)
    mask = img > 0.25 * img.max()
    rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
    height, width = rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1  # mm (1 mm pixels)
    assert 200 <= height <= 232, (height, width)  # squashed (voxel units) it would be ~113
    assert 1.2 < height / width < 1.8, (height, width)
    # upright: the skull's top (slice 1) is at the top of the image, the neck at the bottom
    top, bottom = mask[rows[0] : rows[0] + 20].sum(), mask[rows[-1] - 20 : rows[-1]].sum()
    assert top < bottom * 1.5  # a rounded crown above, the neck cut flat below

    # zoom in a little with the wheel and pan: the picture changes, the scale bar follows
    shot0 = _viewport_png(page)
    sb0 = _scalebar(page)
    box = page.locator("#frame").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    n = frames(page)
    page.mouse.move(cx, cy)
    page.mouse.wheel(0, -150)
    _full_frame_after(page, n, "a frame after the wheel")
    sb1 = _check_scalebar(page, diag)
    assert sb1["mm_per_px"] < 0.9 * sb0["mm_per_px"]
    n = frames(page)
    _ctrl_drag(page, cx, cy, 6, 4, 5)
    _full_frame_after(page, n, "a frame after the pan")
    g = _geom(page)
    assert g["cu"] < 0 and g["cv"] < 0
    assert np.abs(_viewport_png(page) - shot0).mean() > 1.0, "zoom and pan did not change the image"
    _check_scalebar(page, diag)
    save_shot(page, "screenshot_cthead.png")
    assert not page.problems, page.problems
