"""fvr_numba.testing.forked: each run a process of its own, ending as ``python ARGV`` would."""

import os
import subprocess
import time

import pytest

from fvr_numba.testing.forked import Forker


@pytest.fixture(scope="module")
def fk():
    with Forker(preload=("numpy", "fvr_numba.testing.forked")) as f:
        yield f


def _script(tmp_path, name, text):
    (tmp_path / name).write_text(text)
    return name


def test_exit_codes_output_and_a_fresh_namespace(fk, tmp_path):
    s = _script(tmp_path, "a.py", "import sys\nprint('out', sys.argv[1:], __name__)\nFLAG = 1\nraise SystemExit(3)\n")
    r = fk.run([s, "x"], cwd=tmp_path)
    assert (r.returncode, r.stdout, r.stderr) == (3, "out ['x'] __main__\n", "")
    s = _script(tmp_path, "b.py", "print('FLAG' in globals())\n")
    r = fk.run([s], cwd=tmp_path)
    assert (r.returncode, r.stdout) == (0, "False\n")  # nothing of the run before
    s = _script(tmp_path, "c.py", "import sys\nprint('on err', file=sys.stderr)\nundefined_name\n")
    r = fk.run([s], cwd=tmp_path)
    assert r.returncode == 1 and r.stderr.startswith("on err\n") and "NameError: name 'undefined_name'" in r.stderr
    s = _script(tmp_path, "d.py", "raise SystemExit('a message')\n")
    r = fk.run([s], cwd=tmp_path)
    assert (r.returncode, r.stderr) == (1, "a message\n")


def test_cwd_env_module_threads_and_atexit(fk, tmp_path):
    s = _script(
        tmp_path,
        "e.py",
        "import atexit, os, threading, time\n"
        "atexit.register(lambda: print('atexit'))\n"
        "t = threading.Thread(target=lambda: (time.sleep(0.2), print('thread')))\n"
        "t.start()\n"
        "print(os.getcwd(), os.environ.get('FORKED_TEST'), os.environ.get('HOME'))\n",
    )
    r = fk.run([s], cwd=tmp_path, env={"FORKED_TEST": "yes"})
    assert r.returncode == 0, r.stderr
    assert r.stdout == f"{tmp_path} yes None\nthread\natexit\n"  # the thread joined, then atexit
    assert os.environ.get("FORKED_TEST") is None  # this process's environment is untouched
    r = fk.run(["-m", "json.tool", "--help"])
    assert r.returncode == 0 and "usage:" in r.stdout


def test_timeout_kills_the_child_and_the_forker_goes_on(fk, tmp_path):
    s = _script(tmp_path, "f.py", "import time\ntime.sleep(60)\n")
    with pytest.raises(subprocess.TimeoutExpired):
        fk.run([s], cwd=tmp_path, timeout=0.5)
    s = _script(tmp_path, "g.py", "print('again')\n")
    assert fk.run([s], cwd=tmp_path).stdout == "again\n"


def test_spawn_runs_children_side_by_side_like_popen(fk, tmp_path):
    """spawn answers at once; two children run together; poll, wait, terminate and kill behave
    as subprocess.Popen's (negative signal numbers); stdout and stderr to one appended file."""
    import signal

    s = _script(tmp_path, "h.py", "import sys, time\nprint('started', flush=True)\ntime.sleep(60)\n")
    log = tmp_path / "both.log"
    log.write_text("before\n")
    a = fk.spawn([s], cwd=tmp_path, stdout=log, stderr=log, append=True)
    b = fk.spawn([s], cwd=tmp_path)
    assert a.pid != b.pid and a.poll() is None and b.poll() is None
    with pytest.raises(subprocess.TimeoutExpired):
        a.wait(0.2)
    q = _script(tmp_path, "i.py", "import sys\nprint('quick')\nprint('err', file=sys.stderr)\nraise SystemExit(7)\n")
    assert fk.run([q], cwd=tmp_path).returncode == 7  # while both sleep
    t0 = time.monotonic()
    while "started" not in log.read_text():  # a has started (before the signal ends it)
        assert time.monotonic() - t0 < 30
        time.sleep(0.01)
    a.terminate()
    b.kill()
    assert (a.wait(30), b.wait(30)) == (-signal.SIGTERM, -signal.SIGKILL)
    assert a.poll() == -signal.SIGTERM and a.returncode == -signal.SIGTERM
    a.kill()  # an ended child: nothing happens
    c = fk.spawn([q], cwd=tmp_path, stdout=log, stderr=log, append=True)
    assert c.wait(30) == 7
    assert log.read_text() == "before\nstarted\nquick\nerr\n"


def test_spawn_limits_descriptors_and_close_kills_what_runs(tmp_path):
    s = _script(tmp_path, "j.py", "import resource\nprint(resource.getrlimit(resource.RLIMIT_NOFILE)[0])\n")
    out = tmp_path / "out"
    with Forker(preload=("numpy", "fvr_numba.testing.forked")) as f:
        assert f.spawn([s], cwd=tmp_path, stdout=out, nofile=64).wait(30) == 0
        assert out.read_text() == "64\n"
        sleeper = f.spawn([_script(tmp_path, "k.py", "import time\ntime.sleep(60)\n")], cwd=tmp_path)
        assert sleeper.poll() is None
    with pytest.raises(ProcessLookupError):  # killed and reaped when the Forker closed
        os.kill(sleeper.pid, 0)


def test_imports_alike_compares_the_variables_read_at_import(fk):
    env = dict(os.environ)
    assert fk.imports_alike(env)
    assert fk.imports_alike(dict(env, FVR_MAX_UPLOAD_MB="4"))  # read when the app starts
    assert not fk.imports_alike(dict(env, NUMBA_THREADING_LAYER="workqueue" + env.get("NUMBA_THREADING_LAYER", "")))
