"""House rules that a reader of the code can check (issue 21, "How it is judged"), read from the
source with :mod:`ast` only (nothing of the project is imported, so this runs in a second):

* no function over 120 lines and no class over 350 (``def``/``class`` line to its last line,
  docstring included) in ``fvr_numba/``, ``service/``, ``bench/`` and ``tests/``, except the
  kernels (``fvr_numba/kernels/``);
* environment variables read only where configuration enters: ``fvr_numba/_jit.py``,
  ``fvr_numba/cli.py``, ``service/settings.py``, ``fvr_numba/testing/config.py`` (the test
  infrastructure) and ``bench/common.py`` (the benchmarks).

A child process's environment built as a *copy* of this one is not a read and is allowed
anywhere.  The test tells them apart by the shape of the expression: a copy takes the whole
mapping -- ``dict(os.environ, ...)``, ``os.environ.copy()``, or a dict comprehension over
``os.environ.items()`` (which may filter names out) -- while a read or a write names one
variable: ``os.environ[...]``, ``os.environ.get/setdefault/pop(...)``, ``... in os.environ``,
``os.getenv(...)``, ``os.putenv``, or ``environ``/``getenv`` imported from :mod:`os`.  Any other
use of ``os.environ`` counts as a read.
"""

from __future__ import annotations

import ast
import functools
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TREES = ("fvr_numba", "service", "bench", "tests")
MAX_FUNCTION = 120
MAX_CLASS = 350

#: Functions or classes allowed over the limit, each with its reason.  Keep it empty: split instead.
LONG_ALLOWED: set[tuple[str, str]] = set()  # (path, name) pairs; none needed

#: Where configuration enters, so environment variables may be read.
ENV_READERS = {
    "fvr_numba/_jit.py",
    "fvr_numba/cli.py",
    "service/settings.py",
    "fvr_numba/testing/config.py",
    "bench/common.py",
}

#: Reads of the environment elsewhere, each with its reason.
ENV_ALLOWED = {
    # asserts that FVR_DATA_DIR/FVR_DEMO are *absent*: the check that settings reach the app
    # without the environment, not configuration read
    "tests/test_service_parts.py",
    # a forked child takes the whole environment it is given (as subprocess's env=), reading no
    # variable; its test asserts that the parent's environment stays untouched
    "fvr_numba/testing/forked.py",
    "tests/test_forked.py",
}


@functools.cache
def _parsed(rel: str, source: str) -> ast.Module:
    return ast.parse(source, rel)


@functools.cache
def _sources() -> tuple[tuple[str, str], ...]:
    """(path from the repository, text) of every Python file of TREES."""
    out = []
    for tree in TREES:
        for p in sorted((ROOT / tree).rglob("*.py")):
            parts = p.relative_to(ROOT).parts
            if any(part.startswith(".") or part == "__pycache__" for part in parts):
                continue
            out.append((p.relative_to(ROOT).as_posix(), p.read_text(encoding="utf-8")))
    return tuple(out)


def _statements(nodes):
    """Every statement under ``nodes``, nested ones included (expressions are not entered:
    a def or class is always a statement, so this finds them all, and fast)."""
    for node in nodes:
        yield node
        for field in ("body", "orelse", "finalbody", "handlers", "cases"):
            sub = getattr(node, field, None)
            if isinstance(sub, list):
                yield from _statements(sub)


def long_definitions(rel: str, source: str) -> list[str]:
    """The functions over MAX_FUNCTION lines and classes over MAX_CLASS lines of one file
    (none for a kernel module), as ``path:line name (n lines)``."""
    if rel.startswith("fvr_numba/kernels/"):
        return []
    out = []
    for node in _statements(_parsed(rel, source).body):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            limit, kind = MAX_FUNCTION, "function"
        elif isinstance(node, ast.ClassDef):
            limit, kind = MAX_CLASS, "class"
        else:
            continue
        n = node.end_lineno - node.lineno + 1
        if n > limit and (rel, node.name) not in LONG_ALLOWED:
            out.append(f"{rel}:{node.lineno} {kind} {node.name} ({n} lines > {limit})")
    return out


def _is_os_environ(node) -> bool:
    return (
        isinstance(node, ast.Attribute)
        and node.attr in ("environ", "environb")
        and isinstance(node.value, ast.Name)
        and node.value.id == "os"
    )


def _copies(tree) -> set[int]:
    """ids of the ``os.environ`` nodes that are copied whole (see the module's docstring)."""
    ok = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Name) and f.id == "dict" and node.args and _is_os_environ(node.args[0]):
                ok.add(id(node.args[0]))  # dict(os.environ, NAME=...)
            elif isinstance(f, ast.Attribute) and f.attr == "copy" and _is_os_environ(f.value) and not node.args:
                ok.add(id(f.value))  # os.environ.copy()
        elif isinstance(node, ast.DictComp):
            for gen in node.generators:
                it = gen.iter
                if (
                    isinstance(it, ast.Call)
                    and isinstance(it.func, ast.Attribute)
                    and it.func.attr == "items"
                    and _is_os_environ(it.func.value)
                ):
                    ok.add(id(it.func.value))  # {k: v for k, v in os.environ.items() if ...}
    return ok


def environment_reads(rel: str, source: str) -> list[str]:
    """The reads (or writes) of environment variables in one file outside the places allowed,
    as ``path:line what``."""
    if (
        rel in ENV_READERS
        or rel in ENV_ALLOWED
        or not any(w in source for w in ("environ", "getenv", "putenv", "unsetenv"))
    ):
        return []  # (without those words there is nothing to find: not parsed, for speed)
    tree = _parsed(rel, source)
    copies = _copies(tree)
    out = []
    for node in ast.walk(tree):
        if _is_os_environ(node) and id(node) not in copies:
            out.append(f"{rel}:{node.lineno} os.{node.attr}")
        elif (
            isinstance(node, ast.Attribute)
            and node.attr in ("getenv", "getenvb", "putenv", "unsetenv")
            and isinstance(node.value, ast.Name)
            and node.value.id == "os"
        ):
            out.append(f"{rel}:{node.lineno} os.{node.attr}")
        elif isinstance(node, ast.ImportFrom) and node.module == "os":
            for a in node.names:
                if a.name in ("environ", "environb", "getenv", "getenvb", "putenv", "unsetenv"):
                    out.append(f"{rel}:{node.lineno} from os import {a.name}")
    return out


def test_no_long_functions_or_classes():
    found = [msg for rel, src in _sources() for msg in long_definitions(rel, src)]
    assert not found, "split these (or, if one truly cannot be split, allow it with a reason):\n" + "\n".join(found)


def test_long_allowances_are_still_needed():
    """An allowance whose function is short again (or gone) is taken out of LONG_ALLOWED."""
    sources = dict(_sources())
    stale = []
    for rel, name in sorted(LONG_ALLOWED):
        src = sources.get(rel)
        nodes = [] if src is None else [n for n in ast.walk(_parsed(rel, src)) if getattr(n, "name", None) == name]
        if not any(n.end_lineno - n.lineno + 1 > MAX_FUNCTION for n in nodes if hasattr(n, "end_lineno")):
            stale.append(f"{rel} {name}")
    assert not stale, "no longer over the limit, remove from LONG_ALLOWED: " + ", ".join(stale)


def test_environment_read_only_where_configuration_enters():
    found = [msg for rel, src in _sources() for msg in environment_reads(rel, src)]
    assert not found, (
        "environment variables are read only in " + ", ".join(sorted(ENV_READERS)) + "; found:\n" + "\n".join(found)
    )


# ------------------------------------------------------------------- the checks themselves
LONG_FUNCTION = "def f():\n" + "    x = 1\n" * 120
LONG_CLASS = "class C:\n" + "".join(f"    def m{i}(self):\n        return {i}\n\n" for i in range(117))


@pytest.mark.parametrize(
    "src, expected",
    [
        (LONG_FUNCTION, ["service/x.py:1 function f (121 lines > 120)"]),
        ("def f():\n" + "    x = 1\n" * 119, []),
        (LONG_CLASS, ["service/x.py:1 class C (351 lines > 350)"]),
        ("class C:\n" + "    x = 1\n" * 349, []),
        ("class C:\n    " + LONG_FUNCTION.replace("\n", "\n    "), ["service/x.py:2 function f (121 lines > 120)"]),
    ],
)
def test_long_definitions_are_found(src, expected):
    assert long_definitions("service/x.py", src) == expected


def test_kernels_and_allowances_are_exempt(monkeypatch):
    assert long_definitions("fvr_numba/kernels/slice.py", LONG_FUNCTION) == []
    monkeypatch.setattr(sys.modules[__name__], "LONG_ALLOWED", {("fvr_numba/preparation.py", "prepare")})
    assert long_definitions("fvr_numba/preparation.py", LONG_FUNCTION.replace("def f", "def prepare")) == []
    assert long_definitions("fvr_numba/preparation.py", LONG_FUNCTION) != []


@pytest.mark.parametrize(
    "src",
    [
        "import os\nX = os.environ.get('FVR_X')\n",
        "import os\nX = os.environ['FVR_X']\n",
        "import os\nX = 'FVR_X' in os.environ\n",
        "import os\nX = os.getenv('FVR_X')\n",
        "import os\nos.environ.setdefault('FVR_X', '1')\n",
        "import os\nos.environ['FVR_X'] = '1'\n",
        "import os\nX = {k: v for k, v in os.environ.items() if k.startswith('FVR_')}.get('FVR_X')\n"
        "Y = os.environ.items()\n",
        "from os import environ\n",
        "from os import getenv as g\n",
        "import os\nE = os.environ\n",
    ],
)
def test_environment_reads_are_found(src):
    assert environment_reads("fvr_numba/x.py", src), src


@pytest.mark.parametrize(
    "src",
    [
        "import os, subprocess\nsubprocess.run(['x'], env=dict(os.environ, FVR_DEMO='0'))\n",
        "import os\nenv = dict(os.environ)\nenv['PYTHONPATH'] = 'x'\n",
        "import os\nenv = os.environ.copy()\n",
        "import os\nenv = {k: v for k, v in os.environ.items() if k != 'PYTHONPATH'}\n",
        "import os\ns = 'os.environ.get in a string is no read'\n",
    ],
)
def test_copies_for_a_child_are_not_reads(src):
    assert environment_reads("fvr_numba/x.py", src) == [], src


def test_the_readers_may_read():
    assert environment_reads("service/settings.py", "import os\nX = os.environ.get('FVR_X')\n") == []
    assert environment_reads("bench/common.py", "import os\nX = os.getenv('FVR_X')\n") == []
