"""How the browser tests get their browser, without one: ``make browser`` says that installing
Chromium needs root and lets the tests be skipped, except under CI; the tests' own check skips
with the same advice, or fails under CI."""

import shutil
import subprocess
from pathlib import Path

import pytest

from fvr_numba.testing import browser

ROOT = Path(__file__).resolve().parents[1]


def _make_browser(tmp_path, *, ci, chromium):
    """``make browser`` as a user without root: ``id`` says uid 1000, ``sudo`` refuses, and an
    ``apt-get`` that would fail loudly if it were run."""
    fake = tmp_path / "bin"
    fake.mkdir(exist_ok=True)
    for name, body in (("id", "echo 1000"), ("sudo", "exit 1"), ("apt-get", "echo apt-get was run >&2; exit 3")):
        f = fake / name
        f.write_text(f"#!/bin/sh\n{body}\n")
        f.chmod(0o755)
    env = {"PATH": f"{fake}:/usr/bin:/bin", "HOME": str(tmp_path), "FVR_CHROMIUM": str(chromium), "CI": ci}
    return subprocess.run(
        ["make", "-s", "--no-print-directory", "-C", str(ROOT), "browser"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_browser_without_root_says_so_and_skips_outside_ci(tmp_path):
    missing = tmp_path / "no-chromium"
    r = _make_browser(tmp_path, ci="", chromium=missing)
    assert r.returncode == 0, r.stderr
    assert "needs root" in r.stderr and "sudo apt-get install chromium" in r.stderr, r.stderr
    assert "will be skipped" in r.stderr and "apt-get was run" not in r.stderr, r.stderr
    r = _make_browser(tmp_path, ci="false", chromium=missing)
    assert r.returncode == 0 and "will be skipped" in r.stderr, r.stderr


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_browser_under_ci_fails_without_chromium(tmp_path):
    r = _make_browser(tmp_path, ci="true", chromium=tmp_path / "no-chromium")
    assert r.returncode != 0, r.stderr
    assert "needs root" in r.stderr and "must run" in r.stderr, r.stderr


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_browser_with_chromium_present_does_nothing(tmp_path):
    exe = tmp_path / "chromium"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    r = _make_browser(tmp_path, ci="true", chromium=exe)
    assert r.returncode == 0 and r.stderr == "", r.stderr


def test_require_chromium_skips_with_the_way_to_install_it(tmp_path):
    pytest.importorskip("playwright.sync_api")
    with pytest.raises(pytest.skip.Exception) as e:
        browser.require_chromium(str(tmp_path / "no-chromium"), ci=False)
    assert "needs root" in str(e.value) and "sudo apt-get install chromium" in str(e.value)
    with pytest.raises(RuntimeError, match="must run"):
        browser.require_chromium(str(tmp_path / "no-chromium"), ci=True)
    exe = tmp_path / "chromium"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    assert browser.require_chromium(str(exe), ci=True).sync_playwright


@pytest.mark.parametrize(
    "value, expected", [("", False), ("0", False), ("false", False), ("False", False), ("true", True), ("1", True)]
)
def test_under_ci(value, expected):
    assert browser.under_ci(value) is expected


def test_no_shared_browser_outside_the_browser_tests():
    """tests/conftest.py closes the browser tests' shared Chromium before any other test (this
    file runs right after theirs): no Playwright event loop is left running in this thread."""
    import asyncio

    assert not browser._SHARED
    asyncio.run(asyncio.sleep(0))
