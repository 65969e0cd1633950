"""fvr_numba imports no module that (directly or through others) imports it back.

The graph is read from the sources (module-level and function-level imports alike), with
Python's rules: importing ``a.b.c`` first runs the packages ``a`` and ``a.b`` (except those the
importer is itself inside: they are already running), ``from P import name`` needs ``P`` to be
initialised unless every name is a submodule of ``P``.  A second test imports every module
as the first of fvr_numba, so an order that only works from one entry point fails here too.
"""

from __future__ import annotations

import ast
import functools
import subprocess
import sys
from pathlib import Path

import fvr_numba

PKG = Path(fvr_numba.__file__).resolve().parent


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        parts = p.relative_to(PKG.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _import_nodes(tree: ast.Module):
    """The ``import`` / ``from ... import`` statements of ``tree`` at any depth (in functions,
    classes, ``if``/``try``/``with``/``match`` blocks): the same ones ``ast.walk`` finds, but only
    statements are visited (an expression holds no statement)."""
    todo = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
            continue
        todo.extend(
            c for c in ast.iter_child_nodes(node) if isinstance(c, (ast.stmt, ast.excepthandler, ast.match_case))
        )


def _inside(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


@functools.cache
def import_graph() -> dict[str, set[str]]:
    """Module -> the fvr_numba modules importing it runs (see the module doc); read once (the
    tests only read it)."""
    mods = _modules()
    graph = {}
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        named = set()
        for node in _import_nodes(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                named.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module
                subs = {f"{source}.{a.name}" for a in node.names if f"{source}.{a.name}" in mods}
                named.update(subs)
                if len(subs) < len(node.names):
                    named.add(source)  # a name defined by the module itself: it must have run
        deps = set()
        for target in named:
            parts = target.split(".")
            for k in range(1, len(parts) + 1):
                step = ".".join(parts[:k])
                # the importer's own packages are already running (not a dependency), unless named
                if step == target or not _inside(name, step):
                    deps.add(step)
        graph[name] = {d for d in deps if d in mods and d != name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m) :] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def test_import_graph_is_acyclic():
    graph = import_graph()
    assert {
        "fvr_numba.io",
        "fvr_numba.io.formats",
        "fvr_numba.io.stacks",
        "fvr_numba.parsing",
        "fvr_numba.errors",
        "fvr_numba.cli",
    } <= set(graph)
    # the edges that matter here are seen (a function-level import included)
    assert "fvr_numba.io.nrrd" in graph["fvr_numba.io.stacks"]
    assert "fvr_numba.io" in graph["fvr_numba.cli"]
    assert "fvr_numba.errors" in graph["fvr_numba.parsing"]
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_checker_sees_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_error_types_and_parsers_import_no_reader():
    graph = import_graph()
    for leaf in ("fvr_numba.errors", "fvr_numba.parsing"):
        reach, todo = set(), [leaf]
        while todo:
            for m in graph[todo.pop()] - reach:
                reach.add(m)
                todo.append(m)
        assert not any(_inside(m, "fvr_numba.io") for m in reach), (leaf, sorted(reach))


def test_every_module_imports_first():
    """Each module imported as the first of fvr_numba (numpy, numba and the like loaded already).
    Importing a module runs ``import fvr_numba`` first (the package before its modules), so
    that import comes first, once; each module it does not load is then imported in a child
    forked from that state -- the state a fresh interpreter has when it imports that module."""
    names = sorted(_modules())
    code = (
        "import importlib, os, sys, traceback\n"
        "importlib.import_module('fvr_numba')\n"
        "by_package = {m for m in sys.modules if m == 'fvr_numba' or m.startswith('fvr_numba.')}\n"
        "tried, failed = 0, []\n"
        f"for name in {names!r}:\n"
        "    if name in by_package:\n"
        "        continue\n"
        "    pid = os.fork()\n"
        "    if pid == 0:\n"
        "        try:\n"
        "            importlib.import_module(name)\n"
        "            code = 0\n"
        "        except BaseException:\n"
        "            traceback.print_exc()\n"
        "            code = 1\n"
        "        sys.stderr.flush()\n"
        "        os._exit(code)\n"
        "    tried += 1\n"
        "    if os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) != 0:\n"
        "        failed.append(name)\n"
        "print('ok' if not failed else 'failed', len(by_package), tried, *failed)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=PKG.parent)
    assert r.returncode == 0 and r.stdout.startswith("ok"), r.stdout + r.stderr[-3000:]
    _, by_package, tried = r.stdout.split()
    assert int(by_package) + int(tried) == len(names) and int(tried) > 0  # every module, once


def test_no_test_module_imports_another_and_bench_imports_no_test():
    """Shared helpers live in fvr_numba.testing: tests/ and bench/ import from there, never a
    test module (nor a `tests` package, which no longer exists)."""
    root = Path(__file__).resolve().parents[1]
    bad = []
    for folder in ("tests", "bench", "docs"):
        for path in sorted((root / folder).glob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            for node in _import_nodes(tree):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                bad += [
                    f"{folder}/{path.name}: {n}"
                    for n in names
                    if n == "tests" or n.startswith(("tests.", "test_", "conftest"))
                ]
    assert not bad, bad
    assert not (root / "tests" / "__init__.py").exists()


def test_public_api_has_numpydoc():
    """Every public function of ``fvr_numba`` documents each parameter and what it returns."""
    import inspect
    import re

    missing = []
    for name in fvr_numba.__all__:
        f = getattr(fvr_numba, name)
        if not inspect.isfunction(f):
            continue
        doc = inspect.getdoc(f) or ""
        missing += [f"{name}: {s}" for s in ("Parameters", "Returns") if f"\n{s}\n{'-' * len(s)}\n" not in doc]
        missing += [
            f"{name}: parameter {p}"
            for p in inspect.signature(f).parameters
            if not p.startswith("_") and not re.search(rf"^\**{re.escape(p)}( :|$|,)", doc, re.M)
        ]
    assert not missing, missing


def test_readers_sit_below_the_renderer():
    """No reader (fvr_numba.io) reaches the renderer, the preparation or a kernel, even through
    function-level imports: the geometry they need lives in fvr_numba.geometry."""
    graph = import_graph()
    above = ("fvr_numba.rendering", "fvr_numba.planning", "fvr_numba.preparation", "fvr_numba.kernels")
    for mod in sorted(m for m in graph if _inside(m, "fvr_numba.io")):
        reach, todo = set(), [mod]
        while todo:
            for m in graph[todo.pop()] - reach:
                reach.add(m)
                todo.append(m)
        bad = sorted(m for m in reach if any(_inside(m, a) for a in above))
        assert not bad, (mod, bad)
    assert "fvr_numba.geometry" in graph["fvr_numba.parsing"]
