"""Where am I looking, on the page (real headless Chromium, Debian's, via Playwright): the
patient-orientation letters at the frame's edges for a DICOM series at two known views (and
their agreement with the server's header while dragging), the axis triad turning without the
server, a ruler measurement of a known distance, the turntable download, the help overlay and
an accessibility check of every control.  Screenshots go to ``FVR_SCREENSHOT_DIR`` when set,
none are taken otherwise.
"""

import io
import time

import httpx
import numpy as np
import pytest
from PIL import Image

import fvr_numba as fvr
from fvr_numba.testing.browser import (
    accessibility_nodes,
    frames,
    full_frame_after,
    open_page,
    require_chromium,
    save_shot,
    shot_dir,
    unlabeled_controls,
    wait_for,
)

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]

playwright_api = require_chromium()


@pytest.fixture(scope="module")
def server(live_server):
    return live_server("browser-orient")


@pytest.fixture(scope="module")
def page(server):
    with open_page(playwright_api, server.url + "/") as pg:
        wait_for(lambda: frames(pg) >= 1, 60, "the first frame")
        yield pg


def _edges(pg):
    return {k: pg.locator(f"#edge-{k}").inner_text() for k in ("left", "right", "top", "bottom")}


def _angles(pg):
    a = pg.locator("#angles")
    return tuple(float(a.get_attribute(f"data-{k}")) for k in ("azimuth", "elevation", "roll"))


def _upload(pg, path, name_in_title):
    pg.set_input_files("#file", str(path))
    wait_for(lambda: "Ready" in pg.locator("#up-status").inner_text(), 180, "upload and preparation")
    wait_for(lambda: name_in_title in pg.locator("#vol-title").inner_text(), 30, "the new volume to be shown")
    wait_for(lambda: pg.locator("#frame").get_attribute("data-preview") == "0", 60, "a full frame")


def _drag(pg, x, y, dx, dy, steps, pause=0.03):
    pg.mouse.move(x, y)
    pg.mouse.down()
    for i in range(1, steps + 1):
        pg.mouse.move(x + dx * i, y + dy * i)
        time.sleep(pause)
    pg.mouse.up()


def _centre(pg, sel="#frame"):
    b = pg.locator(sel).bounding_box()
    return b["x"] + b["width"] / 2, b["y"] + b["height"] / 2


# ---------------------------------------------------------------------------- letters
def test_letters_on_a_dicom_series(page, server, tmp_path):
    pytest.importorskip("pydicom")
    from scipy.ndimage import gaussian_filter

    from fvr_numba.testing.containers import chiral_object
    from fvr_numba.testing.dicom import dicom_slice, zip_series

    # LPS: a block at the patient's Left, a rod towards the Head, a bump at the back (smoothed, so
    # the band-limited picture does not ring)
    v = np.round(gaussian_filter(np.pad(chiral_object(), 3).astype(float), 1.0)).astype(np.int16)
    members = [
        (
            f"ct/{k}.dcm",
            dicom_slice(
                k,
                shape=v[k].shape,
                iop=(1, 0, 0, 0, 1, 0),
                dz=2.0,
                pixel_spacing=(1.0, 1.0),
                pixels=v[k],
                intercept=0.0,
            ),
        )
        for k in range(len(v))
    ]
    p = tmp_path / "series.zip"
    p.write_bytes(zip_series(members))
    page.locator("#up-shading").uncheck()
    _upload(page, p, "series.zip")
    vid = page.locator("#volumes li.active").get_attribute("data-id")
    rec = httpx.get(server.url + f"/api/volumes/{vid}").json()
    assert rec["frame"] == "LPS" and rec["format"] == "dicom"

    # axial, from the feet: the patient's left on the image's right, anterior at the top
    n = frames(page)
    page.locator("#v-axial").click()
    full_frame_after(page, n, "the axial view")
    assert _edges(page) == {"left": "R", "right": "L", "top": "A", "bottom": "P"}
    img = page.locator("#frame")
    assert img.get_attribute("data-orientation") == "L\\P" == img.get_attribute("data-server-orientation")
    save_shot(page, "screenshot_orientation_axial.png")

    # coronal, from the front: head up, the patient's left on the image's right
    n = frames(page)
    page.locator("#v-front").click()
    full_frame_after(page, n, "the front view")
    assert _edges(page) == {"left": "R", "right": "L", "top": "H", "bottom": "F"}
    assert img.get_attribute("data-server-orientation") == "L\\F"
    # the anatomy is where the letters say: the Left block on the right, the Head rod at the top
    r = httpx.get(
        server.url + f"/api/volumes/{vid}/view.npy",
        params=dict(zip(("azimuth", "elevation", "roll"), _angles(page)), size=64),
    )
    a = np.load(io.BytesIO(r.content))
    assert a[:, 40:].sum() > 1.5 * a[:, :24].sum()  # right half brighter (the block)
    assert a[:24].sum() > 1.2 * a[40:].sum()  # top brighter (the rod)
    # a measurement on it (the README's picture): the body's height, by the ruler
    page.locator("#ruler-btn").click()
    b = page.locator("#frame").bounding_box()
    _drag(page, b["x"] + 0.42 * b["width"], b["y"] + 0.25 * b["height"], 0, 0.05 * b["height"], 10, pause=0.01)
    assert page.locator("#ruler-label").is_visible()
    save_shot(page, "screenshot_orientation.png")
    page.keyboard.press("Escape")  # clears it and ends measuring
    assert page.locator("#ruler-btn").get_attribute("aria-pressed") == "false"

    # while dragging, every frame's letters are the page's own and agree with the server's header
    seen = set()
    cx, cy = _centre(page)
    page.mouse.move(cx, cy)
    page.mouse.down()
    for i in range(1, 16):
        page.mouse.move(cx + 9 * i, cy + 4 * i)
        time.sleep(0.05)
        seen.add(
            (
                img.get_attribute("data-preview"),
                img.get_attribute("data-orientation"),
                img.get_attribute("data-server-orientation"),
            )
        )
    page.mouse.up()
    full_frame_after(page, frames(page), "the full frame after the drag")
    assert any(s[0] == "1" for s in seen), "no preview frame while dragging"
    for _, mine, theirs in seen:
        assert mine == theirs, seen
    assert img.get_attribute("data-orientation-mismatch") is None
    rows, cols = fvr.View(*_angles(page)).patient_orientation()
    edges = _edges(page)
    assert (edges["right"], edges["bottom"]) == (rows, cols), (edges, rows, cols)
    assert not page.problems, page.problems


# ---------------------------------------------------------------------------- triad
def _triad(pg):
    t = pg.locator("#triad")
    return np.array([[float(c) for c in t.get_attribute(f"data-axis{k}").split(",")] for k in range(3)])


def test_triad_turns_with_the_view_without_the_server(page, server):
    page.goto(server.url + "/")
    wait_for(lambda: frames(page) >= 1, 60, "the first frame")
    page.locator("#volumes li", has_text="headsq").locator(".vname").click()  # the newest is shown first
    wait_for(lambda: "headsq" in page.locator("#vol-title").inner_text(), 30, "the demo")
    full_frame_after(page, 1, "a full frame")
    # the demo has no patient frame: world axes, x y z
    assert sorted(page.locator("#triad text").all_text_contents()) == ["x", "y", "z"]
    assert _edges(page)["right"].startswith(("+", "-"))
    t0 = _triad(page)
    R = fvr.View(*_angles(page)).matrix
    assert np.allclose(t0, R, atol=2e-3)  # axis k on screen: (R[k,0] right, R[k,1] down), R[k,2] away

    # no view can be fetched: the triad still turns with every key press
    page.route("**/view.*", lambda route: route.abort())
    page.locator("#viewport").focus()
    for _ in range(3):
        page.keyboard.press("ArrowLeft")
    time.sleep(0.3)
    t1 = _triad(page)
    page.unroute("**/view.*")
    page.problems.clear()  # the aborted requests
    turn = fvr.View(*_angles(page)).matrix
    assert np.allclose(t1, turn, atol=2e-3)
    # three 5-degree turns about the screen's vertical axis, the near side to the left (a drag to
    # the left): the screen-x components rotate by -15 degrees
    assert np.allclose(t1, R @ fvr.View(-15, 0, 0).matrix, atol=2e-3)
    assert np.abs(t1 - t0).max() > 0.1
    # and it turns during a drag, in step with the angles
    n = frames(page)
    cx, cy = _centre(page)
    _drag(page, cx, cy, 12, -6, 8)
    full_frame_after(page, n, "a frame after the drag")
    assert np.allclose(_triad(page), fvr.View(*_angles(page)).matrix, atol=2e-3)
    assert not page.problems, page.problems


# ---------------------------------------------------------------------------- ruler
def test_ruler_measures_a_known_distance(page, server, tmp_path):
    # two bright markers 40 mm apart along x, in a volume of anisotropic voxels (z 2, y 1.5, x 0.8 mm)
    z, y, x = np.meshgrid(np.arange(24), np.arange(40), np.arange(80), indexing="ij")
    v = np.where((z > 3) & (z < 20) & (y > 7) & (y < 32) & (x > 7) & (x < 72), 20.0, 0.0)
    for xc in (14.5, 64.5):  # (64.5 - 14.5) * 0.8 = 40 mm apart, smooth blobs (no ringing)
        v += 4000.0 * np.exp(-(((z - 11.5) * 2) ** 2 + ((y - 19.5) * 1.5) ** 2 + ((x - xc) * 0.8) ** 2) / (2 * 2.5**2))
    v = v.astype(np.float32)
    path = tmp_path / "markers.npy"
    np.save(path, v)
    page.fill("#up-spacing", "2,1.5,0.8")
    page.locator("#up-shading").uncheck()  # no lights here: the preparation without its shading part
    _upload(page, path, "markers.npy")
    page.fill("#up-spacing", "")
    n = frames(page)
    page.locator("#v-axial").click()  # looks down z: image right = +x, down = +y
    full_frame_after(page, n, "the axial view")

    # find the markers in the frame on screen (its pixels, read back through a canvas)
    box = page.locator("#frame").bounding_box()
    w, h, grey = page.evaluate("""() => {
        const img = document.getElementById('frame'), c = document.createElement('canvas');
        c.width = img.naturalWidth; c.height = img.naturalHeight;
        const g = c.getContext('2d'); g.drawImage(img, 0, 0);
        const d = g.getImageData(0, 0, c.width, c.height).data, out = [];
        for (let i = 0; i < d.length; i += 4) out.push(d[i]);
        return [c.width, c.height, out];
    }""")
    im = np.array(grey, dtype=float).reshape(h, w)
    ys, xs = np.nonzero(im > 0.5 * im.max())
    scale = w / box["width"]  # image pixels per CSS pixel
    centres = []
    for side in (xs < w / 2, xs >= w / 2):
        wts = im[ys[side], xs[side]]
        centres.append(np.array([(xs[side] * wts).sum(), (ys[side] * wts).sum()]) / wts.sum())
    pa, pb = ((c + 0.5) / scale for c in centres)  # CSS pixels from the frame's corner
    pixel = float(page.locator("#scalebar").get_attribute("data-mm-per-px"))  # mm per CSS pixel
    assert abs(np.hypot(*(pb - pa)) * pixel - 40.0) < 2 * pixel  # the markers are where the geometry says

    # Ruler on, drag from one marker to the other
    page.locator("#ruler-btn").click()
    assert page.locator("#ruler-btn").get_attribute("aria-pressed") == "true"
    n = frames(page)
    a = (box["x"] + pa[0], box["y"] + pa[1])
    _drag(page, a[0], a[1], (pb[0] - pa[0]) / 10, (pb[1] - pa[1]) / 10, 10, pause=0.01)
    label = page.locator("#ruler-label")
    assert label.is_visible()
    mm = float(label.get_attribute("data-mm"))
    frame_pixel = mm / float(label.get_attribute("data-px"))  # mm per image pixel of the frame on screen
    assert abs(mm - 40.0) <= frame_pixel, (mm, frame_pixel)  # within one pixel
    assert label.inner_text() == f"{float(f'{mm:.3g}'):g} mm"
    assert frames(page) == n, "measuring must not turn the view"
    save_shot(page, "screenshot_ruler.png")

    # zooming keeps the measurement on the same points (through the preview frames too)
    n = frames(page)
    line0 = page.locator("#ruler-line")
    x1, x2 = (float(line0.get_attribute(k)) for k in ("x1", "x2"))
    cx, cy = _centre(page)
    page.mouse.move(cx, cy)
    page.mouse.wheel(0, -200)
    wait_for(lambda: frames(page) > n, 30, "a frame after the wheel")
    assert float(label.get_attribute("data-mm")) == pytest.approx(mm, rel=1e-9)
    full_frame_after(page, n, "a full frame after the wheel")
    z = float(page.locator("#geom").get_attribute("data-zoom"))
    y1, y2 = (float(line0.get_attribute(k)) for k in ("x1", "x2"))
    assert abs(y2 - y1) == pytest.approx(abs(x2 - x1) * z / 1.15, rel=0.02)

    # alt-drag measures too, with the Ruler off; then a rotation clears it
    page.locator("#ruler-btn").click()
    assert page.locator("#ruler-btn").get_attribute("aria-pressed") == "false" and not label.is_visible()
    page.keyboard.down("Alt")
    _drag(page, cx - 50, cy, 10, 0, 10, pause=0.01)
    page.keyboard.up("Alt")
    assert label.is_visible() and float(label.get_attribute("data-mm")) > 0
    page.locator("#viewport").focus()
    page.keyboard.press("ArrowUp")
    assert not label.is_visible(), "a rotation clears the ruler"
    assert not page.problems, page.problems


# ---------------------------------------------------------------------------- turntable
def test_turntable_download(page, server):
    wait_for(lambda: page.locator("#frame").get_attribute("data-preview") == "0", 60, "a full frame")
    page.fill("#turn-n", "8")
    with page.expect_download(timeout=120_000) as dl:
        page.locator("#turn").click()
    assert dl.value.suggested_filename.endswith("_n8.gif")
    im = Image.open(dl.value.path())
    assert im.format == "GIF" and im.n_frames == 8 and im.size[0] == im.size[1] <= 384
    wait_for(lambda: "Saved" in page.locator("#turn-status").inner_text(), 10, "the saved status")
    assert page.locator("#turn-progress").get_attribute("aria-valuenow") == "100"
    # a bad frame count is refused on the page
    page.fill("#turn-n", "0")
    page.locator("#turn").click()
    assert "1 to 360" in page.locator("#turn-status").inner_text()
    page.fill("#turn-n", "36")
    assert not page.problems, page.problems


# ---------------------------------------------------------------------------- help and accessibility
def test_help_overlay_and_every_control_labelled(page, server, tmp_path):
    page.goto(server.url + "/")
    wait_for(lambda: frames(page) >= 1, 60, "the first frame")
    help_ = page.locator("#help")
    assert not help_.is_visible()
    page.locator("#viewport").focus()
    page.keyboard.press("?")
    assert help_.is_visible() and page.locator("#help-btn").get_attribute("aria-expanded") == "true"
    text = help_.inner_text()
    for needle in (
        "drag",
        "shift-drag",
        "ctrl/⌘-drag",
        "wheel",
        "double-click",
        "alt-drag",
        "two fingers",
        "pinch",
        "PageUp",
        "← →",
        "↑ ↓",
        "+ −",
        "m",
        "Esc",
        "?",
        "Tab",
    ):
        assert needle in text, needle
    assert page.evaluate("document.activeElement.id") == "help-close"
    save_shot(page, "screenshot_help.png")
    page.keyboard.press("Escape")
    assert not help_.is_visible() and page.evaluate("document.activeElement.id") == "viewport"
    page.locator("#help-btn").click()
    assert help_.is_visible()
    page.locator("#help-close").click()
    assert not help_.is_visible()

    # Chromium's accessibility tree: every control has a name
    nodes = accessibility_nodes(page)
    unlabeled = unlabeled_controls(page, nodes)
    assert not unlabeled, unlabeled
    roles = {n["role"]["value"] for n in nodes if not n.get("ignored") and "role" in n}
    assert {"button", "slider", "checkbox", "combobox", "spinbutton", "application"} <= roles, roles
    (shot_dir(tmp_path) / "aria_snapshot.yaml").write_text(page.locator("body").aria_snapshot())

    # every enabled, visible control is reached with Tab
    ids = page.evaluate("""() => {
        const sel = 'button, input, select, a[href], [tabindex]:not([tabindex="-1"])';
        return [...document.querySelectorAll(sel)].filter((el) => !el.disabled && el.offsetParent !== null
            && getComputedStyle(el).visibility !== 'hidden' && !el.closest('#help')).map((el, i) => {
            el.dataset.tabcheck = String(i); return i; });
    }""")
    page.evaluate("document.activeElement && document.activeElement.blur()")
    reached = set()
    for _ in range(len(ids) + 40):
        page.keyboard.press("Tab")
        v = page.evaluate("document.activeElement && document.activeElement.dataset.tabcheck")
        if v is not None:
            reached.add(int(v))
        if len(reached) == len(ids):
            break
    missing = page.evaluate(
        "(ids) => ids.map((i) => document.querySelector(`[data-tabcheck='${i}']`)).map((el) => el.id || el.outerHTML.slice(0, 80))",
        sorted(set(ids) - reached),
    )
    assert not missing, missing
    # the ruler toggles from the keyboard too
    page.locator("#viewport").focus()
    page.keyboard.press("m")
    assert page.locator("#ruler-btn").get_attribute("aria-pressed") == "true"
    page.keyboard.press("Escape")
    assert page.locator("#ruler-btn").get_attribute("aria-pressed") == "false"
    assert not page.problems, page.problems
