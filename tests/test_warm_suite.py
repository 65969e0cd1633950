"""fvr_numba.testing.warm_suite: the suite's extra kernel variants compiled once per cache."""

import subprocess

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
