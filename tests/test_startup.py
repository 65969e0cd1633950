"""The first use: one kernel cache folder for every entry point, nothing compiled at import, the
parallel parts of the kernels, the compile-ahead warm-up, and the service's warming state."""

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from fvr_numba import _jit
from fvr_numba.testing.kernel_counts import PRELUDE

# ----------------------------------------------------------------------------- the cache folder


def test_cache_dir_env_wins(monkeypatch, tmp_path):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    assert _jit._choose_cache_dir() == str(tmp_path / "mine")


def test_cache_dir_in_a_venv_is_the_venvs(monkeypatch, tmp_path):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "venv"))
    monkeypatch.setattr(sys, "base_prefix", str(tmp_path / "base"))
    assert _jit._choose_cache_dir() == str(tmp_path / "venv" / "numba-cache")


def test_cache_dir_outside_a_venv_is_the_user_cache(monkeypatch, tmp_path):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(sys, "base_prefix", sys.prefix)
    assert _jit._choose_cache_dir() == str(tmp_path / "xdg" / "fvr_numba" / "numba")


def test_cache_dir_skips_a_read_only_venv(monkeypatch, tmp_path):
    venv = tmp_path / "venv"
    venv.mkdir()
    (venv / "numba-cache").write_text("a file, not a folder")  # cannot be created as a folder
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(sys, "prefix", str(venv))
    monkeypatch.setattr(sys, "base_prefix", str(tmp_path / "base"))
    assert _jit._choose_cache_dir() == str(tmp_path / "xdg" / "fvr_numba" / "numba")


def _child_env(**extra):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(extra)
    return env


_FRESH = (
    PRELUDE
    + """
import os, fvr_numba, fvr_numba.cli, fvr_numba.service.app
from fvr_numba import _jit
from fvr_numba.kernels import prep, slice, spatial, image, profile, warm
print(json.dumps({"counts": n, "cache": [_jit.CACHE_DIR, os.environ['NUMBA_CACHE_DIR']]}))
"""
)


@pytest.fixture(scope="module")
def fresh_imports(tmp_path_factory):
    """One fresh Python, without NUMBA_CACHE_DIR, that imports plain fvr_numba, the CLI module, the
    service's module and the kernels' modules: what it compiled and loaded meanwhile, and the cache
    folder it chose (read by the two tests below, one child for both)."""
    home = tmp_path_factory.mktemp("home")
    r = subprocess.run(
        [sys.executable, "-c", _FRESH], env=_child_env(HOME=str(home)), capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.splitlines()[-1])


def test_every_entry_point_shares_the_venvs_cache(fresh_imports):
    """Plain Python, the CLI module and the service's module, without NUMBA_CACHE_DIR, in this
    interpreter's venv: the same folder, and the one the children of the warm-up inherit."""
    if sys.prefix == sys.base_prefix:
        pytest.skip("the suite does not run in a virtual environment")
    want = str(Path(sys.prefix) / "numba-cache")
    assert fresh_imports["cache"] == [want, want]


# ----------------------------------------------------------------------------- nothing at import
def test_nothing_compiled_or_loaded_at_import(fresh_imports):
    assert fresh_imports["counts"] == {"compiled": 0, "loaded": 0}


# ----------------------------------------------------------------------------- parallel_for
def _record(lo, hi, seen, lock):
    with lock:
        seen.append((lo, hi, threading.get_ident()))


@pytest.mark.parametrize("n", [1, 2, 7, 100])
def test_parallel_for_covers_the_range_once(n):
    seen, lock = [], threading.Lock()
    _jit.parallel_for(_record, n, seen, lock)
    parts = sorted((lo, hi) for lo, hi, _ in seen)
    assert parts[0][0] == 0 and parts[-1][1] == n
    assert all(a[1] == b[0] for a, b in zip(parts, parts[1:]))
    assert len(parts) == min(n, __import__("numba").get_num_threads())


def test_parallel_for_runs_nothing_for_an_empty_range():
    seen = []
    _jit.parallel_for(lambda lo, hi: seen.append((lo, hi)), 0)
    assert seen == []


def test_parallel_for_raises_a_parts_error_after_every_part():
    done = []

    def part(lo, hi):
        if lo > 0:
            raise ValueError("second part")
        done.append(lo)

    import numba

    if numba.get_num_threads() < 2:
        pytest.skip("one thread: a single part")
    with pytest.raises(ValueError, match="second part"):
        _jit.parallel_for(part, 10)
    assert done == [0]


def test_parallel_for_inside_a_pool_thread_runs_whole():
    import numba

    if numba.get_num_threads() < 2:
        pytest.skip("one thread: a single part")
    seen, lock = [], threading.Lock()
    fut = _jit._pool().submit(_jit.parallel_for, _record, 10, seen, lock)
    fut.result()
    assert [(lo, hi) for lo, hi, _ in seen] == [(0, 10)]


# ----------------------------------------------------------------------------- warm-up
def test_compile_ahead_matches_what_render_passes():
    """The warm-up compiles the slice kernel with exactly the types rendering passes: a render
    afterwards adds no signature (else the warm-up would compile for nothing)."""
    import fvr_numba as fvr
    from fvr_numba.kernels import slice as KS
    from fvr_numba.kernels import warm

    vol = np.zeros((10, 9, 8), np.float32)
    vol[3:7, 2:6, 2:6] = 1.0
    specs = [fvr.prepare(vol, shading=True), fvr.prepare(vol, storage="float32"), fvr.prepare(vol)]
    specs[2].data.flags.writeable = False  # as a memory-mapped spectrum: no compile of its own
    assert {s.data.dtype for s in specs} == {np.dtype(np.uint16), np.dtype(np.uint32)}
    for dt in (np.uint16, np.uint32):
        warm.compile_extract(dt)
        warm.compile_extract(dt, depth_cued=True)
    kernels = (KS._extract_tiles, KS._extract_tiles_d)
    before = [len(k.signatures) for k in kernels]
    lights = [fvr.Light((1, 1, 1), (1, 0.5, 0.5))]
    for s in specs:
        fvr.render(s, fvr.View(20, 10, 0), preview=True)
        fvr.render(s, fvr.View(20, 10, 0), clip=True)
    fvr.render(specs[0], fvr.View(20, 10, 0), lights=lights, ambient=0.2, depth_cue=0.3)
    assert [len(k.signatures) for k in kernels] == before


def test_warm_parallel_rejects_an_unknown_group():
    from fvr_numba.kernels import warm

    with pytest.raises(ValueError, match="groups"):
        warm.warm_parallel(["nope"])


def test_warm_parallel_skips_once_marked(monkeypatch, tmp_path):
    from fvr_numba.kernels import warm

    marker = tmp_path / "done"
    marker.write_bytes(b"")
    monkeypatch.setattr(warm, "_marker", lambda: marker)
    started = []
    monkeypatch.setattr(warm.subprocess, "Popen", lambda *a, **k: started.append(a))
    assert warm.warm_parallel() == {"skipped": True, "failed": []}
    assert started == []


@pytest.mark.parametrize("fail", [None, "render"])
def test_warm_parallel_runs_each_group_in_its_own_process(monkeypatch, tmp_path, fail):
    from fvr_numba.kernels import warm

    monkeypatch.setattr(warm, "_marker", lambda: tmp_path / "done")
    started = []

    class P:
        def __init__(self, cmd, **kw):
            self.group = cmd[-1]
            started.append(self.group)

        def wait(self, timeout=None):
            return 1 if self.group == fail else 0

    monkeypatch.setattr(warm.subprocess, "Popen", P)
    res = warm.warm_parallel()
    assert sorted(started) == sorted(warm.GROUPS)
    assert res == {"skipped": False, "failed": [fail] if fail else []}
    assert (tmp_path / "done").exists() is (fail is None)


# ----------------------------------------------------------------------------- the service
def test_health_answers_warming_then_ready(monkeypatch, tmp_path):
    from fastapi.testclient import TestClient

    from fvr_numba.service import app as sapp
    from fvr_numba.service.settings import Settings

    go = threading.Event()
    real = sapp._warm_up

    def slow(app, store, n):
        go.wait(60)
        real(app, store, n)

    monkeypatch.setattr(sapp, "_warm_up", slow)
    from fvr_numba.kernels import warm

    monkeypatch.setattr(warm, "warm_parallel", lambda: {"skipped": True, "failed": []})
    app = sapp.create_app(Settings(data_dir=tmp_path / "data", demo=False))
    with TestClient(app) as c:
        h = c.get("/api/health").json()
        assert h["status"] == "ok" and h["state"] == "warming" and h["warm_seconds"] is None
        go.set()
        for _ in range(600):
            h = c.get("/api/health").json()
            if h["state"] != "warming":
                break
            threading.Event().wait(0.1)
        assert h["state"] == "ready" and h["warm_stage"] == "done" and h["warm_seconds"] >= 0


def test_openblas_one_thread_even_when_numpy_came_first():
    code = (
        "import ctypes, numpy, fvr_numba\n"
        "libs = {l.split()[-1] for l in open('/proc/self/maps') if 'openblas' in l and 'numpy' in l}\n"
        "fn = [getattr(ctypes.CDLL(p), n, None) for p in libs for n in "
        "('scipy_openblas_get_num_threads64_', 'openblas_get_num_threads64_', 'openblas_get_num_threads')]\n"
        "fn = [f for f in fn if f is not None]\n"
        "print(fn[0]() if fn else 'none')\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout.split()[-1]
    if out == "none":
        pytest.skip("numpy without a bundled OpenBLAS here")
    assert out == "1"


def test_warm_parallel_skips_while_another_process_warms(monkeypatch, tmp_path, forked):
    from fvr_numba.kernels import warm

    monkeypatch.setattr(warm, "_marker", lambda: tmp_path / "done")
    held = warm._try_lock(tmp_path / "done.lock")
    assert held is not None
    code = (
        "import sys, json; from pathlib import Path; from fvr_numba.kernels import warm; "
        f"print(json.dumps(warm._try_lock(Path({str(tmp_path / 'done.lock')!r})) is None))"
    )
    r = forked.run_code(code, cwd=tmp_path, timeout=300)  # another process (forked, its imports made)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split()[-1] == "true"
    held.close()
    started = []
    monkeypatch.setattr(warm.subprocess, "Popen", lambda *a, **k: started.append(a) or None)
    monkeypatch.setattr(warm, "_try_lock", lambda path: None)
    assert warm.warm_parallel() == {"skipped": True, "failed": []}
    assert started == []
