"""fvr_numba.testing.warm_suite: the suite's extra kernel variants compiled once per cache."""

import subprocess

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
