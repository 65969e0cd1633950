"""The rotate page in a real headless Chromium (Debian's), driven by Playwright for Python.

It loads the page, uploads a volume through the file picker, drags, and checks that the image
changed and the angles moved; it saves screenshots to ``FVR_SCREENSHOT_DIR`` when that is set (e.g.
``docs/``; none otherwise).
"""

import io
import time
from pathlib import Path

import numpy as np
import pytest

from fvr_numba.testing.browser import frames, open_page, require_chromium, save_shot, wait_for

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]

playwright_api = require_chromium()


@pytest.fixture(scope="module")
def server(live_server):
    return live_server("browser")


@pytest.fixture(scope="module")
def page(server):
    with open_page(playwright_api) as pg:
        yield pg


def _angles(pg):
    a = pg.locator("#angles")
    return tuple(float(a.get_attribute(f"data-{k}") or "nan") for k in ("azimuth", "elevation", "roll"))


def test_page_loads_demo(page, server, tmp_path):
    page.goto(server.url + "/")
    wait_for(lambda: frames(page) >= 1, 60, "the first frame")
    assert "headsq" in page.locator("#vol-title").inner_text()
    assert "ready" in page.locator("#health").inner_text()
    wait_for(lambda: page.locator("#frame").get_attribute("data-preview") == "0", 30, "a full frame")
    time.sleep(0.3)
    save_shot(page, "screenshot.png")
    assert not page.problems, page.problems


def test_upload_drag_and_controls(page, server, tmp_path):
    # a volume that is not symmetric, so every rotation changes the picture
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in (36, 40, 44)], indexing="ij")
    v = ((x / 0.8) ** 2 + (y / 0.45) ** 2 + (z / 0.6) ** 2 < 1) * 80.0
    v += ((np.abs(x - 0.35) < 0.12) & (np.abs(y + 0.1) < 0.12)) * 120.0
    vol = tmp_path / "phantom.npy"
    np.save(vol, v.astype(np.float32))

    page.set_input_files("#file", str(vol))
    wait_for(lambda: "Ready" in page.locator("#up-status").inner_text(), 120, "upload and preparation")
    assert "100%" in (page.locator("#progress-bar").get_attribute("style") or "")
    wait_for(lambda: "phantom.npy" in page.locator("#vol-title").inner_text(), 30, "the new volume to be shown")
    wait_for(lambda: page.locator("#frame").get_attribute("data-preview") == "0", 30, "a full frame")
    n0 = frames(page)
    time.sleep(0.3)
    before = page.locator("#viewport").screenshot()
    a0 = _angles(page)

    box = page.locator("#viewport").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx, cy)
    page.mouse.down()
    for i in range(1, 11):
        page.mouse.move(cx + 14 * i, cy + 5 * i)
        time.sleep(0.03)
    wait_for(lambda: frames(page) > n0, 30, "a preview frame while dragging")
    page.mouse.up()
    wait_for(
        lambda: page.locator("#frame").get_attribute("data-preview") == "0" and frames(page) > n0 + 1,
        30,
        "the full frame on release",
    )
    time.sleep(0.3)
    after = page.locator("#viewport").screenshot()
    a1 = _angles(page)
    assert a1 != a0 and max(abs(p - q) for p, q in zip(a0, a1)) > 5, (a0, a1)
    from PIL import Image

    im0 = np.asarray(Image.open(io.BytesIO(before)).convert("L"), dtype=float)
    im1 = np.asarray(Image.open(io.BytesIO(after)).convert("L"), dtype=float)
    assert np.abs(im0 - im1).mean() > 1.0, "the image did not change"

    # arrow keys turn too
    n1 = frames(page)
    page.locator("#viewport").focus()
    page.keyboard.press("ArrowLeft")
    wait_for(lambda: frames(page) > n1, 30, "a frame after the arrow key")
    assert _angles(page) != a1

    # x-ray mode and a light change the picture and the badge
    page.locator("#xray").check()
    wait_for(lambda: page.locator("#mode-badge").inner_text().lower() == "x-ray", 10, "x-ray badge")
    n2 = frames(page)
    page.locator("#ambient").fill("0.3")
    wait_for(lambda: frames(page) > n2, 30, "an ambient (RGB) frame")
    page.locator("#xray").uncheck()
    n3 = frames(page)
    page.locator(".light input[type=checkbox]").first.check()
    wait_for(lambda: page.locator("#mode-badge").inner_text().lower() == "lit" and frames(page) > n3, 30, "a lit frame")
    assert "ms" in page.locator("#timing").inner_text()

    # save as PNG downloads a PNG
    with page.expect_download() as dl:
        page.locator("#save").click()
    path = dl.value.path()
    assert Path(path).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # and the line integrals as a NumPy file: the lit view's RGB floats at the frame's size
    with page.expect_download() as dl:
        page.locator("#save-npy").click()
    assert dl.value.suggested_filename.endswith(".npy")
    arr = np.load(dl.value.path(), allow_pickle=False)
    assert arr.dtype == np.float32 and arr.ndim == 3 and arr.shape[2] == 3 and np.isfinite(arr).all()
    save_shot(page, "screenshot-phantom.png")
    assert not page.problems, page.problems


def _two_blobs(n=44, off=13):
    """Two equal blobs on the z axis at z = -off and +off voxels from the centre: seen along z
    they overlap; with a depth cue the near one is brighter."""
    z, y, x = np.meshgrid(*[np.arange(n) - (n - 1) / 2] * 3, indexing="ij")
    v = sum(np.exp(-(x**2 + y**2 + (z - c) ** 2) / (2 * 2.5**2)) for c in (-off, off))
    return (100 * v).astype(np.float32)


def _saved_npy(pg):
    with pg.expect_download() as dl:
        pg.locator("#save-npy").click()
    return np.load(dl.value.path(), allow_pickle=False)


def test_drag_is_a_trackball(page, server, tmp_path):
    """The near side follows the pointer (as VTK's trackball): two blobs one behind the other
    along the view, the near one made brighter by the server's depth cue (d = 1 at the front,
    1 - c at the back); after dragging right the brighter is right of the other, after
    dragging down below it.  The arrow keys turn the same way."""
    vol = tmp_path / "blobs.npy"
    np.save(vol, _two_blobs())
    page.goto(server.url + "/")
    wait_for(lambda: frames(page) >= 1, 60, "the first frame")
    page.locator("#up-shading").uncheck()  # no lights here (the depth cue needs no shading part)
    page.set_input_files("#file", str(vol))
    wait_for(lambda: "Ready" in page.locator("#up-status").inner_text(), 120, "upload and preparation")
    wait_for(lambda: "blobs.npy" in page.locator("#vol-title").inner_text(), 30, "the blobs to be shown")
    page.locator("#depth").fill("1")

    def drag_from_axial(dx, dy, keys=None):
        n = frames(page)
        page.locator("#v-axial").click()  # view along +z: the blobs overlap
        wait_for(lambda: _angles(page) == (0, 0, 0), 10, "the axial view")
        wait_for(
            lambda: page.locator("#frame").get_attribute("data-preview") == "0" and frames(page) > n,
            30,
            "the axial frame",
        )
        n = frames(page)
        if keys:
            page.locator("#viewport").focus()
            for _ in range(5):
                page.keyboard.press(keys)
        else:
            box = page.locator("#viewport").bounding_box()
            cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            page.mouse.move(cx, cy)
            page.mouse.down()
            for i in range(1, 11):
                page.mouse.move(cx + dx * i / 10, cy + dy * i / 10)
                time.sleep(0.03)
            page.mouse.up()
        wait_for(
            lambda: page.locator("#frame").get_attribute("data-preview") == "0" and frames(page) > n, 30, "a full frame"
        )
        img = _saved_npy(page)  # the view's line integrals with the depth cue
        cols, rows = img.sum(axis=0), img.sum(axis=1)
        h, w = img.shape
        return (cols[w // 2 + 2 :].sum(), cols[: w // 2 - 2].sum()), (
            rows[h // 2 + 2 :].sum(),
            rows[: h // 2 - 2].sum(),
        )

    (right, left), _ = drag_from_axial(110, 0)
    assert right > 1.3 * left, (right, left)
    _, (down, up) = drag_from_axial(0, 110)
    assert down > 1.3 * up, (down, up)
    (right, left), _ = drag_from_axial(-110, 0)
    assert left > 1.3 * right, (right, left)
    # the keys: 5 x 5 degrees, the near side the arrow's way
    (right, left), _ = drag_from_axial(0, 0, keys="ArrowRight")
    assert right > 1.3 * left, (right, left)
    _, (down, up) = drag_from_axial(0, 0, keys="ArrowUp")
    assert up > 1.3 * down, (down, up)
    page.locator("#depth").fill("0")
    assert not page.problems, page.problems


def test_upload_raw_slice_archive_in_one_drop(page, server, tmp_path):
    """A .tar.gz of headerless slices (as the CThead is published): one drop, read with the
    server's guess for square slices of equal size (byte order included), said in a note, not
    as an error; the layout fields keep the guess and "Read" reads the same file again with an
    edited one.  An atlas image (as the teapot is) asks for its tiles' shape, as a question,
    and "Read" reads it without choosing it again; a different file does not get the layout
    meant for another."""
    import tarfile

    v = (np.arange(20 * 24 * 24, dtype=np.uint16).reshape(20, 24, 24) % 997).astype(np.uint16)
    p = tmp_path / "slices.tar.gz"
    with tarfile.open(p, "w:gz") as tf:
        for k in range(len(v)):
            data = v[k].astype(">u2").tobytes()
            ti = tarfile.TarInfo(f"scan/slice.{k + 1}")
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))
    page.goto(server.url + "/")
    wait_for(lambda: frames(page) >= 1, 60, "the first frame")
    page.set_input_files("#file", str(p))
    wait_for(
        lambda: "slices.tar.gz · 20×24×24 uint16" in page.locator("#vol-title").inner_text(),
        120,
        "the slices, read in one drop",
    )
    wait_for(lambda: "Ready" in page.locator("#up-status").inner_text(), 30, "the ready status")
    assert "err" not in (page.locator("#up-status").get_attribute("class") or "")
    assert page.locator("#raw-opts").is_visible()
    # the guess is in the fields and in the note, read little-endian the slices would be noise
    assert page.input_value("#raw-shape") == "20,24,24" and page.input_value("#raw-dtype") == "uint16"
    assert page.input_value("#raw-order") == "big"
    note = page.locator("#raw-note").inner_text()
    assert "20,24,24 uint16, big-endian" in note and "guess" in note, note
    save_shot(page.locator("aside").first, "screenshot_raw_slices.png")
    # "Read" sends the same file again with an edited layout: a wrong one is an error, named
    page.fill("#raw-shape", "19,24,24")
    page.locator("#raw-read").click()
    wait_for(lambda: "needs 19 slices" in page.locator("#up-status").inner_text(), 60, "the refusal")
    assert "err" in page.locator("#up-status").get_attribute("class")

    # the same voxels as one atlas image (4 x 5 tiles): the page asks for the tiles' shape
    from PIL import Image

    atlas = v.reshape(4, 5, 24, 24).transpose(0, 2, 1, 3).reshape(4 * 24, 5 * 24)
    a = tmp_path / "atlas.png"
    Image.fromarray(atlas).save(a)
    page.set_input_files("#file", str(a))  # the slices' edited layout is not sent with it
    wait_for(lambda: "is one image" in page.locator("#up-status").inner_text(), 60, "the atlas question")
    cls = page.locator("#up-status").get_attribute("class")
    assert "ask" in cls and "err" not in cls, cls
    page.fill("#raw-shape", "20,24,24")
    page.locator("#raw-read").click()
    wait_for(
        lambda: "atlas.png · 20×24×24 uint16" in page.locator("#vol-title").inner_text(),
        120,
        "the atlas to be prepared and shown",
    )
    # the first attempts' 400s are expected (the browser logs every failed request): the
    # slices' first drop, the edited layout's refusal, the atlas' first drop
    assert [m for m in page.problems if "status of 400" not in m] == [], page.problems
    assert sum("status of 400" in m for m in page.problems) == 3, page.problems
    page.problems.clear()
