"""fvr_numba.testing.warm_suite: the suite's extra kernel variants compiled once per cache."""

import subprocess
from pathlib import Path

import pytest

from fvr_numba.testing import warm_suite


def test_marker_skips_and_finish_writes_it(tmp_path, monkeypatch):
    marker = tmp_path / "m.done"
    monkeypatch.setattr(warm_suite, "marker", lambda: marker)
    started = []

    def fake_start():
        with monkeypatch.context() as m:
            m.setattr(subprocess, "Popen", lambda cmd, **kw: started.append(cmd) or "proc")
            return warm_suite.start()

    assert fake_start() == "proc" and started[0][-2:] == ["-m", "fvr_numba.testing.warm_suite"]
    assert not warm_suite.finish(subprocess.Popen(["false"])) and not marker.exists()  # a failure: no marker
    assert warm_suite.finish(subprocess.Popen(["true"])) and marker.exists()
    assert fake_start() is None and len(started) == 1  # done once: nothing started again
    assert warm_suite.finish(None)


def test_the_marker_names_the_sources():
    m = warm_suite.marker()
    assert m.name.startswith("fvr-warm-suite-") and m.suffix == ".done"
    assert m.parent.is_dir()


def test_a_fresh_cache_compiles_the_variants_in_the_prepare_groups_process(tmp_path, monkeypatch):
    from fvr_numba.kernels import warm

    marker, warm_marker = tmp_path / "suite.done", tmp_path / "warm.done"
    monkeypatch.setattr(warm_suite, "marker", lambda: marker)
    monkeypatch.setattr(warm, "_marker", lambda: warm_marker)
    cmds = []

    class Proc:
        def __init__(self, cmd, **kw):
            cmds.append(cmd)

        def wait(self, timeout=None):
            return 0

    monkeypatch.setattr(subprocess, "Popen", Proc)
    assert warm_suite.warm() and marker.exists() and warm_marker.exists()
    # two processes, the variants after the prepare group's kernels: none of its own
    assert sorted(c[3:] for c in cmds) == [["prepare", "--then", "fvr_numba.testing.warm_suite"], ["render"]]
    cmds.clear()
    assert warm_suite.warm() and cmds == []  # both done: nothing started
    marker.unlink()
    assert warm_suite.warm() and cmds == [[cmds[0][0], "-m", "fvr_numba.testing.warm_suite"]]  # the variants alone


def test_warm_main_runs_the_groups_then_the_module(monkeypatch):
    from fvr_numba.kernels import warm

    ran = []
    monkeypatch.setitem(warm.GROUPS, "prepare", lambda: ran.append("prepare"))
    monkeypatch.setattr(warm_suite, "compile_variants", lambda: ran.append("variants"))
    assert warm.main(["prepare", "--then", "fvr_numba.testing.warm_suite"]) == 0
    assert ran == ["prepare", "variants"]
    with pytest.raises(ValueError, match="unknown"):
        warm.warm_parallel(then={"nope": "x"})


def _suite_folder(tmp_path):
    """A test folder whose modules import a package of their own (``pkgx``), one of them skipping
    at import as ``pytest.importorskip`` does, one failing."""
    (tmp_path / "pkgx").mkdir()
    (tmp_path / "pkgx" / "__init__.py").write_text("from . import inner\n")
    (tmp_path / "pkgx" / "inner.py").write_text("VALUE = 1\n")
    tests = tmp_path / "tests"
    tests.mkdir()
    (tests / "conftest.py").write_text("import pkgx.inner\n")
    (tests / "test_a.py").write_text("import pkgx\n\ndef test_x():\n    assert pkgx.inner.VALUE\n")
    (tests / "test_b.py").write_text("import pytest\n\npytest.importorskip('no_such_module_xyz')\n")
    (tests / "test_c.py").write_text("raise RuntimeError('broken at import')\n")
    return tests


def test_import_tests_compiles_what_the_modules_import(tmp_path):
    """The imports process (run as ``make test`` starts it) writes the bytecode of what the test
    modules import; a module that skips or fails at import is passed over."""
    import importlib.util
    import os
    import sys

    tests = _suite_folder(tmp_path)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    code = "import sys; from pathlib import Path; from fvr_numba.testing import warm_suite as w; print(w.import_tests(Path(sys.argv[1])))"
    r = subprocess.run([sys.executable, "-c", code, str(tests)], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["2"]  # conftest and test_a; test_b skipped, test_c broken
    for name in ("__init__", "inner"):
        assert Path(importlib.util.cache_from_source(str(tmp_path / "pkgx" / f"{name}.py"))).exists(), name


def test_start_imports_only_where_bytecode_is_missing(tmp_path, monkeypatch):
    import sys
    import types

    tests = _suite_folder(tmp_path)
    monkeypatch.setattr(warm_suite, "bytecode_missing", lambda: False)
    assert warm_suite.start_imports(tests) is None  # nothing to do: no process
    monkeypatch.setattr(warm_suite, "bytecode_missing", lambda: True)
    proc = warm_suite.start_imports(tests)
    assert proc.args[-3:] == ["fvr_numba.testing.warm_suite", "--imports", str(tests)]
    marker = tmp_path / "variants.done"
    monkeypatch.setattr(warm_suite, "marker", lambda: marker)
    assert warm_suite.finish(proc, mark=False) and not marker.exists()  # the variants' marker is not its
    # a Python that writes no bytecode never starts one
    monkeypatch.undo()
    monkeypatch.setattr(sys, "flags", types.SimpleNamespace(dont_write_bytecode=True))
    assert warm_suite.bytecode_missing() is False


def test_warm_waits_for_the_imports(tmp_path, monkeypatch):
    order = []

    class Proc:
        def wait(self, timeout=None):
            order.append("imports waited")
            return 0

    monkeypatch.setattr(warm_suite, "start_imports", lambda tests: order.append(("imports", tests)) or Proc())
    monkeypatch.setattr(warm_suite, "_warm_kernels", lambda: order.append("kernels") or True)
    assert warm_suite.warm(tests=tmp_path)
    assert order == [("imports", tmp_path), "kernels", "imports waited"]
    order.clear()
    assert warm_suite.warm() and order == ["kernels"]  # no folder: no imports process
