"""The page's layout at two window sizes, 1280x720 (a laptop) and 820x1000 (a narrow window, one
column), in real headless Chromium (Debian's) via Playwright: the edge letters clear of every
overlay (the hint, the title, the readout, the scale bar, the triad, the mode badge), each
readout line on one line and whole, a long file name wrapped only after its separators, the
triad's end-on axis label beside its ring, not behind the origin, a cached frame said to be
cached (not its first render's server time replayed) and the top bar on one line.  Screenshots
(taken only when ``FVR_SCREENSHOT_DIR`` is set) show each size."""

import time

import numpy as np
import pytest

from fvr_numba.testing.browser import (
    frames,
    full_frame_after,
    open_page,
    require_chromium,
    save_shot,
    wait_for,
)

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]

playwright_api = require_chromium()

SIZES = [(1280, 720), (820, 1000)]
LONG_NAME = "scanner_export_2024-05-17_series0003_reconstructedIsotropic_head.npy"
OVERLAYS = ["vol-title", "readout", "hint", "mode-badge", "scalebar", "triad"]


@pytest.fixture(scope="module")
def server(live_server):
    return live_server("browser-layout")


@pytest.fixture(scope="module")
def long_named(tmp_path_factory):
    """A small asymmetric volume under a long file name."""
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in (20, 22, 24)], indexing="ij")
    v = (((x / 0.8) ** 2 + (y / 0.5) ** 2 + (z / 0.6) ** 2) < 1) * 50.0 + (np.abs(x - 0.3) < 0.15) * 40.0
    p = tmp_path_factory.mktemp("long") / LONG_NAME
    np.save(p, v.astype(np.float32))
    return p


def _full_frame_after(pg, n, what):
    full_frame_after(pg, n, what, 60)


def _boxes(pg, ids):
    """Visible elements' boxes (x0, y0, x1, y1) by id."""
    return pg.evaluate(
        """(ids) => Object.fromEntries(ids.map((id) => [id, document.getElementById(id)])
            .filter(([, el]) => el && !el.classList.contains('hidden') && el.getBoundingClientRect().width > 0)
            .map(([id, el]) => { const r = el.getBoundingClientRect(); return [id, [r.left, r.top, r.right, r.bottom]]; }))""",
        ids,
    )


def _overlap(a, b):
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _line_breaks(pg, sel):
    """The characters before each line break of an element's text (soft wraps only: not at
    its newlines), found from the characters' boxes."""
    return pg.evaluate(
        """(sel) => {
        const el = document.querySelector(sel), out = [];
        const walker = document.createTreeWalker(el, NodeFilter.SHOW_TEXT);
        let prev = null, prevTop = null, node;
        while ((node = walker.nextNode())) {
            for (let i = 0; i < node.data.length; i++) {
                const ch = node.data[i];
                if (ch === '\\n') { prevTop = null; prev = ch; continue; }
                const r = document.createRange(); r.setStart(node, i); r.setEnd(node, i + 1);
                const rect = r.getClientRects()[0];
                if (!rect) { prev = ch; continue; }  // a blank collapsed at the end of a line
                if (prevTop !== null && rect.top > prevTop + 2) out.push(prev + '|' + ch);
                prevTop = rect.top; prev = ch;
            }
        }
        return out;
    }""",
        sel,
    )


def _check_letters_clear(pg, what):
    boxes = _boxes(pg, OVERLAYS + [f"edge-{k}" for k in ("left", "right", "top", "bottom")])
    edges = {k: v for k, v in boxes.items() if k.startswith("edge-")}
    assert len(edges) == 4, (what, boxes)
    for e, eb in edges.items():
        for o in OVERLAYS:
            if o in boxes:
                assert not _overlap(eb, boxes[o]), (what, e, pg.locator(f"#{e}").inner_text(), o, eb, boxes[o])


def _check_readout_lines(pg, what):
    lines = pg.evaluate(
        """() => [...document.querySelectorAll('#readout > div')].filter((d) => d.textContent).map((d) => ({
            id: d.id, text: d.textContent, lines: d.textContent.split('\\n').length,
            height: d.getBoundingClientRect().height, lh: parseFloat(getComputedStyle(d).lineHeight),
            cut: d.scrollWidth > d.clientWidth + 1 }))"""
    )
    assert {d["id"] for d in lines} >= {"angles", "geom", "timing", "srv-timing"}, lines
    for d in lines:
        assert d["height"] <= d["lines"] * d["lh"] + 1, (what, d)  # no line wrapped
        assert not d["cut"], (what, d)  # nor cut short


def _triad_labels(pg):
    return pg.evaluate(
        """() => { const svg = document.getElementById('triad'), o = svg.getBoundingClientRect();
        const ctm = svg.getScreenCTM(), origin = new DOMPoint(0, 0).matrixTransform(ctm);
        const kids = [...svg.children];
        return { origin: [origin.x, origin.y], lastLine: Math.max(...kids.map((k, i) => k.tagName === 'text' ? -1 : i)),
          firstText: kids.findIndex((k) => k.tagName === 'text'),
          rings: [...svg.querySelectorAll('circle.ring')].map((c) => c.dataset.axis),
          texts: [...svg.querySelectorAll('text')].map((t) => { const r = t.getBoundingClientRect();
            return { axis: t.dataset.axis, box: [r.left, r.top, r.right, r.bottom] }; }) }; }"""
    )


def _check_triad_end_on(pg, axis, what):
    t = _triad_labels(pg)
    assert t["firstText"] > t["lastLine"], (what, t)  # every label over every line and ring
    assert t["rings"] == [axis], (what, t)
    boxes = {x["axis"]: x["box"] for x in t["texts"]}
    b = boxes[axis]
    ox, oy = t["origin"]
    cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
    assert np.hypot(cx - ox, cy - oy) > 14, (what, t)  # beside the ring (radius 7), not on the origin
    assert not (b[0] - 2 < ox < b[2] + 2 and b[1] - 2 < oy < b[3] + 2), (what, t)
    for other, ob in boxes.items():
        if other != axis:
            assert not _overlap(b, ob), (what, axis, other, t)


@pytest.mark.parametrize("size", SIZES, ids=[f"{w}x{h}" for w, h in SIZES])
def test_layout(server, long_named, size, tmp_path):
    w, h = size
    with open_page(playwright_api, server.url + "/", viewport=size) as pg:
        wait_for(lambda: frames(pg) >= 1, 60, "the first frame")
        # the top bar on one line
        bar = pg.evaluate(
            """() => [...document.querySelectorAll('.topbar .name, .topbar .pill, .topbar a')].map(
            (e) => [e.textContent, e.getBoundingClientRect().height])"""
        )
        assert all(hh < 30 for _, hh in bar), bar

        # a long file name: uploaded, it wraps only after its separators, in the title and the status
        pg.locator("#up-shading").uncheck()
        pg.select_option("#up-quality", "fast")
        pg.set_input_files("#file", str(long_named))
        wait_for(lambda: "Ready" in pg.locator("#up-status").inner_text(), 120, "upload and preparation")
        wait_for(lambda: LONG_NAME in pg.locator("#vol-title").inner_text(), 30, "the long name in the title")
        _full_frame_after(pg, 0, "its frame")
        for sel in ("#vol-title", "#up-status", "#volumes li.active .vname"):
            breaks = _line_breaks(pg, sel)
            assert all(b[0] in "._-, ·" or (b[0].islower() and b[2].isupper()) for b in breaks), (sel, breaks)
        assert _line_breaks(pg, "#vol-title") or w > 1000, "the title was expected to wrap at 1280 px"
        save_shot(pg, f"screenshot_layout_{w}x{h}.png", full_page=True)

        # each view twice: the letters clear of the overlays, the readout on its lines; the
        # second time the frame comes from a cache and says so
        for rnd in (0, 1):
            for view in ("v-oblique", "v-front", "v-side", "v-axial"):
                n = frames(pg)
                pg.locator(f"#{view}").click()
                _full_frame_after(pg, n, view)
                what = f"{w}x{h} {view} round {rnd}"
                _check_letters_clear(pg, what)
                _check_readout_lines(pg, what)
                cached = pg.locator("#timing").get_attribute("data-cached")
                srv = pg.locator("#srv-timing").inner_text()
                if rnd == 0 and view == "v-oblique":
                    pass  # the view the volume was first shown in: possibly cached already
                elif rnd == 0:
                    assert cached == "" and srv.startswith("render "), (what, cached, srv)
                else:
                    assert cached in ("browser", "server") and srv.startswith("cached"), (what, cached, srv)
                    assert "render " not in srv.replace("first render", ""), (what, srv)
        # the pan on a line of its own, still clear
        pg.locator("#viewport").focus()
        pg.keyboard.down("Control")
        b = pg.locator("#frame").bounding_box()
        pg.mouse.move(b["x"] + b["width"] / 2, b["y"] + b["height"] / 2)
        pg.mouse.down()
        pg.mouse.move(b["x"] + b["width"] / 2 + 40, b["y"] + b["height"] / 2 + 25, steps=5)
        n = frames(pg)
        pg.mouse.up()
        pg.keyboard.up("Control")
        _full_frame_after(pg, n, "the panned frame")
        assert "pan " in pg.locator("#geom").inner_text()
        _check_readout_lines(pg, f"{w}x{h} panned")
        _check_letters_clear(pg, f"{w}x{h} panned")

        # the triad: axial, z seen end-on pointing away; turned 180 degrees, toward the viewer
        n = frames(pg)
        pg.locator("#v-axial").click()
        _full_frame_after(pg, n, "the axial view")
        _check_triad_end_on(pg, "z", f"{w}x{h} axial")
        save_shot(pg.locator("#triad"), f"triad_away_{w}x{h}.png")
        pg.locator("#viewport").focus()
        for _ in range(12):
            pg.keyboard.press("Shift+ArrowLeft")
        time.sleep(0.2)
        assert float(pg.locator("#triad").get_attribute("data-axis2").split(",")[2]) < -0.99
        _check_triad_end_on(pg, "z", f"{w}x{h} axial from behind")
        save_shot(pg.locator("#triad"), f"triad_toward_{w}x{h}.png")
        _full_frame_after(pg, 0, "the last frame")
        save_shot(pg, f"screenshot_layout_{w}x{h}_axial.png", full_page=True)
        assert not pg.problems, pg.problems
