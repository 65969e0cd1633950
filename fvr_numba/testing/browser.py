"""Shared set-up of the browser tests: Debian's Chromium driven by Playwright for Python.

Never ``playwright install``: the browser is ``/usr/bin/chromium`` (or ``FVR_CHROMIUM``).
``make browser`` (a step of ``make test``) installs the Debian package when it is missing, which
needs root (or password-less sudo); without it the browser tests are skipped with a message
saying how to install it.  Under CI (``CI`` set, and not ``false``/``0``) a missing Chromium or
Playwright is an error: there the browser tests must run.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from pathlib import Path

import pytest

from . import config

#: The browser driven (``FVR_CHROMIUM``, read at import: :func:`.config.chromium`).
CHROMIUM = config.chromium()
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]


INSTALL_HINT = (
    "installing it needs root: `sudo apt-get install chromium` (Debian/Ubuntu), or `make browser` as root; "
    "or set FVR_CHROMIUM to a Chromium binary"
)


def under_ci(value=None) -> bool:
    """Whether the tests run under CI: ``CI`` set and not ``""``, ``0`` or ``false``."""
    v = config.ci() if value is None else value
    return v.strip().lower() not in ("", "0", "false", "no")


def require_chromium(chromium=None, ci=None):
    """The Playwright API module, or a module-level skip saying why and how to install what is
    missing (under CI an error instead).

    Parameters
    ----------
    chromium : str, optional
        The browser's path or name (default :data:`CHROMIUM`).
    ci : bool, optional
        Whether this is CI (default :func:`under_ci`).

    Returns
    -------
    module
        ``playwright.sync_api``.

    Raises
    ------
    RuntimeError
        Under CI, when Playwright or Chromium is missing.
    """
    chromium = CHROMIUM if chromium is None else chromium
    ci = under_ci() if ci is None else ci
    try:
        import playwright.sync_api as api
    except ImportError:
        if ci:
            raise RuntimeError("the browser tests need Playwright for Python: pip install -e '.[test]'") from None
        pytest.skip(
            "browser tests skipped: Playwright is not installed (pip install -e '.[test]')", allow_module_level=True
        )
    if not shutil.which(chromium) and not Path(chromium).exists():
        if ci:
            raise RuntimeError(
                f"CI=true and Chromium ({chromium}) is missing: the browser tests must run; {INSTALL_HINT}"
            )
        pytest.skip(
            f"browser tests skipped: Chromium ({chromium}) is not installed; {INSTALL_HINT}", allow_module_level=True
        )
    return api


def wait_for(pred, timeout=30.0, what="condition"):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


_SHARED: dict = {}


def shared_browser(api):
    """This process's one Chromium (launched on first use, 1.3 s of CPU each time it is saved):
    each :func:`open_page` takes a context of its own in it.  :func:`close_shared` ends it --
    before any code that runs an asyncio event loop in this thread (Playwright's sync API keeps
    its own running here; tests/conftest.py closes it before the first test not marked browser)."""
    b = _SHARED.get("browser")
    if b is None or not b.is_connected():
        close_shared()
        _SHARED["playwright"] = api.sync_playwright().start()
        _SHARED["browser"] = _SHARED["playwright"].chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
    return _SHARED["browser"]


def close_shared() -> None:
    """Close the shared browser and its Playwright (nothing when none was started)."""
    b, pw = _SHARED.pop("browser", None), _SHARED.pop("playwright", None)
    try:
        if b is not None and b.is_connected():
            b.close()
    finally:
        if pw is not None:
            pw.stop()


@contextlib.contextmanager
def open_page(api, url=None, viewport=(1360, 820), **context):
    """A page (``viewport`` = (width, height) CSS pixels, 1360x820 by default) in a fresh browser
    context of the shared browser (:func:`shared_browser`: no cookies, storage or cache of
    another page; ``context``: more of Playwright's ``new_context`` options, e.g.
    ``has_touch=True``), recording page errors and console errors in ``page.problems``."""
    options = {"device_scale_factor": 1, **context}
    ctx = shared_browser(api).new_context(viewport={"width": viewport[0], "height": viewport[1]}, **options)
    try:
        pg = ctx.new_page()
        pg.problems = []
        pg.on("pageerror", lambda e: pg.problems.append(f"pageerror: {e}"))
        pg.on("console", lambda m: pg.problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
        if url:
            pg.goto(url)
        yield pg
    finally:
        ctx.close()


def shot_dir(tmp_path) -> Path:
    """Where screenshots go: ``FVR_SCREENSHOT_DIR`` when set (e.g. docs/), else tmp_path."""
    p = config.screenshot_dir() or Path(tmp_path)
    p.mkdir(parents=True, exist_ok=True)
    return p


def save_shot(target, name: str, **options) -> Path | None:
    """Save ``target``'s screenshot (a page or a locator; ``options``: Playwright's, e.g.
    ``full_page=True``) as ``name`` in ``FVR_SCREENSHOT_DIR`` -- only when that is set (e.g. to
    ``docs/``): no assertion reads these pictures, and each costs the browser a capture and a PNG
    encoding, so a plain test run does not take them.

    Returns
    -------
    pathlib.Path or None
        The file written, or None when no screenshot directory is set.
    """
    folder = config.screenshot_dir()
    if folder is None:
        return None
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    target.screenshot(path=str(path), **options)
    return path


def frames(pg) -> int:
    """How many frames the page has drawn (the #frame element's data-frames)."""
    return int(pg.locator("#frame").get_attribute("data-frames") or 0)


def painted(pg) -> None:
    """Wait until the page has painted what it has drawn so far: two animation frames (the
    first runs before the next paint, the second after it)."""
    pg.evaluate("() => new Promise((ok) => requestAnimationFrame(() => requestAnimationFrame(ok)))")


#: Whether the page has a frame in flight or one waiting to be asked for (app.js's ``state``: the
#: page asks for one frame at a time, so a click while one is in flight is answered after it);
#: null where the page has no such state.
_BUSY = "() => typeof state === 'undefined' ? null : !!(state.inFlight || state.pending)"


def full_frame_after(pg, n: int, what: str, timeout: float = 60.0) -> None:
    """Wait until the page has drawn a full (not preview) frame after its ``n``-th with no other
    frame in flight or waiting (the frame of what was done last, not one asked for before it),
    and painted it (:func:`painted`; the page sets the frame's count and readouts in one task,
    when the image has loaded).  A page without the frame state: 0.2 s more instead."""
    busy = []

    def done():
        if not (frames(pg) > n and pg.locator("#frame").get_attribute("data-preview") == "0"):
            return False
        busy.append(pg.evaluate(_BUSY))
        return busy[-1] is not True

    wait_for(done, timeout, what)
    painted(pg)
    if busy[-1] is None:
        time.sleep(0.2)


def frame_grey(pg):
    """The #frame element's screenshot as a grey float array (rows, columns)."""
    import io

    import numpy as np
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(pg.locator("#frame").screenshot())).convert("L"), dtype=float)


#: The accessibility roles of controls (each must have a name).
INTERACTIVE = {
    "button",
    "checkbox",
    "slider",
    "combobox",
    "textbox",
    "spinbutton",
    "link",
    "radio",
    "switch",
    "menuitem",
    "tab",
    "listbox",
    "option",
    "searchbox",
    "application",
}


def accessibility_nodes(pg) -> list:
    """Chromium's full accessibility tree of the page (the DevTools protocol's AX nodes)."""
    cdp = pg.context.new_cdp_session(pg)
    try:
        return cdp.send("Accessibility.getFullAXTree")["nodes"]
    finally:
        cdp.detach()


def unlabeled_controls(pg, nodes=None) -> list:
    """(role, backend node id) of every control in Chromium's accessibility tree without a name
    (``nodes``: a tree already taken with :func:`accessibility_nodes`)."""
    nodes = accessibility_nodes(pg) if nodes is None else nodes
    return [
        (n["role"]["value"], n.get("backendDOMNodeId"))
        for n in nodes
        if not n.get("ignored")
        and n.get("role", {}).get("value") in INTERACTIVE
        and not (n.get("name", {}).get("value") or "").strip()
    ]
