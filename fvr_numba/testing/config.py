"""The configuration of the test infrastructure: the one module of :mod:`fvr_numba.testing`
(and of the suite in ``tests/``) that reads environment variables.

``FVR_CHROMIUM``
    The Chromium binary the browser tests drive (default ``/usr/bin/chromium``, Debian's).
``CI``
    Set, and not ``""``, ``0``, ``false`` or ``no``: the tests run under CI, where a missing
    Chromium or Playwright is an error instead of a skip.
``FVR_SCREENSHOT_DIR``
    Where the browser tests save their screenshots (e.g. ``docs/``); unset, each test's
    ``tmp_path``.
``FVR_SHARED_DATA``
    The folder of real volumes (default ``../shared/data`` beside the repository); tests that
    use them skip when they are absent.
``FVR_TEST_WARM_DONE``
    Set by the suite's controller process for its pytest-xdist workers: the file written when the
    kernels' warm-up it runs in the background ends (:mod:`fvr_numba.testing.warm_suite`).

Each function reads its variable when called.  A child process's environment built as a copy
(``dict(os.environ, ...)``, as :mod:`~fvr_numba.testing.live` does for the server) is not
configuration and stays where the child is started.
"""

from __future__ import annotations

import os
from pathlib import Path

#: The Chromium binary when ``FVR_CHROMIUM`` is unset.
DEFAULT_CHROMIUM = "/usr/bin/chromium"
#: The real volumes' folder when ``FVR_SHARED_DATA`` is unset: ``../shared/data`` beside the repository.
DEFAULT_SHARED_DATA = Path(__file__).resolve().parents[3] / "shared" / "data"


def chromium() -> str:
    """``FVR_CHROMIUM``, or :data:`DEFAULT_CHROMIUM`.

    Returns
    -------
    str
        The browser's path or name.
    """
    return os.environ.get("FVR_CHROMIUM", DEFAULT_CHROMIUM)


def ci() -> str:
    """``CI`` as given (``""`` when unset); :func:`fvr_numba.testing.browser.under_ci` says what it means.

    Returns
    -------
    str
        The variable's value.
    """
    return os.environ.get("CI", "")


def screenshot_dir() -> Path | None:
    """``FVR_SCREENSHOT_DIR`` when set and not empty, else None.

    Returns
    -------
    Path or None
        The folder for screenshots.
    """
    d = os.environ.get("FVR_SCREENSHOT_DIR")
    return Path(d) if d else None


def shared_data() -> Path:
    """``FVR_SHARED_DATA`` when set and not empty, else :data:`DEFAULT_SHARED_DATA`.

    Returns
    -------
    Path
        The folder of real volumes (it may not exist).
    """
    return Path(os.environ.get("FVR_SHARED_DATA") or DEFAULT_SHARED_DATA)


#: The variable that names the background warm-up's done file (set by the controller, read by the workers).
WARM_DONE_ENV = "FVR_TEST_WARM_DONE"


def warm_done() -> Path | None:
    """``FVR_TEST_WARM_DONE`` as a path, or None when unset (no warm-up in the background).

    Returns
    -------
    Path or None
        The done file.
    """
    name = os.environ.get(WARM_DONE_ENV)
    return Path(name) if name else None


def set_warm_done(path: Path | None) -> None:
    """Set ``FVR_TEST_WARM_DONE`` (None: remove it) in this process's environment, which the
    workers it starts inherit."""
    if path is None:
        os.environ.pop(WARM_DONE_ENV, None)
    else:
        os.environ[WARM_DONE_ENV] = str(path)
