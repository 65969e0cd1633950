"""The documentation runs: every ```python block of README.md and docs/*.md, verbatim.

Each block is written to a file in a fresh temporary folder and run there by the test's own
interpreter in a process of its own (a fresh namespace, nothing shared with the other blocks or
with pytest; forked from one that imported fvr_numba already, :mod:`fvr_numba.testing.forked`;
the kernel cache of ``NUMBA_CACHE_DIR`` is inherited), with a timeout of
:data:`TIMEOUT` seconds.  It passes when the process exits with status 0.  The blocks work on
small data: the built-in demo (``fvr_numba.io.load_demo()``, ``load_demo(units="hu")`` for DRRs)
and the phantoms of ``fvr_numba.testing.phantoms``; files a block reads it writes first.

A block that reads the real volumes of ``../shared/data`` (seen from the project's folder) is
marked by the HTML comment ``<!-- doc-test: needs ../shared/data -->`` on a line of its own just
before its fence (blank lines between are allowed; the comment does not show in the rendered
page).  Such a block runs in ``<tmp>/work`` beside a link ``<tmp>/shared`` to the project's
``../shared``, so its ``../shared/data/...`` paths resolve, and is skipped when the project has
no ``../shared/data``.

The other checks: shell examples that write files (``-o``/``--output``, ``--gif``,
``--png-dir``) never write the same name twice when README.md and then docs/*.md are followed in
order; no text tells anyone to install fvr-numba from a package index it is not on; the README
stays short and says in its first screen how to get ``fvr`` on the PATH; relative links point
to files that exist.
"""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md"] + sorted((REPO / "docs").glob("*.md"))
SHARED = REPO.parent / "shared"
TIMEOUT = 600.0  # seconds per block; a block of the demo takes a few seconds once the kernels are cached
NEEDS = re.compile(r"^<!--\s*doc-test:\s*needs\s+(\S+)\s*-->\s*$")
FENCE = re.compile(r"^```(\w*)\s*$")


def blocks(page: Path, lang: str):
    """(line number, code, needs) of each fenced block of ``lang`` in ``page``."""
    lines = page.read_text(encoding="utf-8").split("\n")
    out, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        start, kind = i, m.group(1)
        j = i + 1
        while j < len(lines) and not lines[j].startswith("```"):
            j += 1
        if j == len(lines):
            raise AssertionError(f"{page.name}:{start + 1}: the fence is never closed")
        if kind == lang:
            k = start - 1
            while k >= 0 and not lines[k].strip():
                k -= 1
            needs = NEEDS.match(lines[k]).group(1) if k >= 0 and NEEDS.match(lines[k]) else None
            out.append((start + 1, "\n".join(lines[start + 1 : j]) + "\n", needs))
        i = j + 1
    return out


PYTHON = [(p, line, code, needs) for p in PAGES for line, code, needs in blocks(p, "python")]


def test_the_pages_have_python_blocks():
    assert len(PYTHON) >= 10
    for page, line, code, _ in PYTHON:
        assert code.strip(), f"{page.name}:{line}: an empty python block"


@pytest.mark.parametrize(
    "page, line, code, needs", PYTHON, ids=[f"{p.relative_to(REPO)}:{line}" for p, line, _, _ in PYTHON]
)
def test_python_block_runs(page, line, code, needs, tmp_path, forked):
    work = tmp_path / "work"
    work.mkdir()
    if needs is not None:
        if needs != "../shared/data":
            raise AssertionError(f"{page.name}:{line}: unknown doc-test need {needs!r}")
        if not (SHARED / "data").is_dir():
            pytest.skip("needs ../shared/data, which this checkout does not have")
        (tmp_path / "shared").symlink_to(SHARED, target_is_directory=True)
    (work / "block.py").write_text(code, encoding="utf-8")
    env = dict(os.environ, MPLBACKEND="Agg")
    try:
        r = forked.run(["block.py"], cwd=work, env=env, timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"{page.name}:{line}: the block ran longer than {TIMEOUT:.0f} s") from None
    assert r.returncode == 0, f"{page.name}:{line}: the block failed:\n{r.stderr[-4000:]}"


#: Options of the shell examples that name a file or folder they write.
WRITES = re.compile(r"(?:^|\s)(?:-o|--output|--gif|--png-dir)(?:\s+|=)(\S+)")


def test_shell_examples_write_distinct_files():
    seen = {}
    for page in PAGES:
        for line, code, _ in blocks(page, "sh"):
            for n, text in enumerate(code.split("\n")):
                text = text.split(" #")[0]
                for target in WRITES.findall(text):
                    target = target.strip("'\"")
                    if target in ("/dev/null", "-"):
                        continue
                    where = f"{page.name}:{line + 1 + n}"
                    assert target not in seen, f"{where} writes {target!r}, as {seen[target]} did before it"
                    seen[target] = where
    assert len(seen) >= 10


def test_no_install_from_a_package_index_the_package_is_not_on():
    """fvr-numba is not on PyPI: hints name the library (pip install nibabel) or the project's
    extra from its folder (.venv/bin/pip install -e '.[nifti]')."""
    bad = re.compile(r"pip install\s+['\"]?fvr[-_]numba")
    files = PAGES + sorted(REPO.glob("bench/*.md"))
    for pkg in ("fvr_numba", "service", "static", "bench"):
        files += sorted(p for p in (REPO / pkg).rglob("*") if p.suffix in (".py", ".js", ".html", ".md"))
    offenders = [
        f"{p.relative_to(REPO)}:{n}"
        for p in files
        for n, text in enumerate(p.read_text(encoding="utf-8").split("\n"), 1)
        if bad.search(text)
    ]
    assert offenders == []


def test_readme_is_short_and_says_how_to_get_fvr_on_the_path():
    lines = (REPO / "README.md").read_text(encoding="utf-8").split("\n")
    assert len(lines) <= 200
    first_screen = "\n".join(lines[:40])
    assert "make serve" in first_screen and "make test" in first_screen
    assert ". .venv/bin/activate" in first_screen and ".venv/bin/fvr" in first_screen


def test_relative_links_resolve():
    link = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
    missing = []
    for page in PAGES + [REPO / "bench" / "RESULTS.md", REPO / "bench" / "README.md"]:
        for target in link.findall(page.read_text(encoding="utf-8")):
            if re.match(r"^[a-z]+:", target):
                continue
            if not (page.parent / target).exists():
                missing.append(f"{page.relative_to(REPO)} -> {target}")
    assert missing == []
