"""fvr_numba.testing.forked: each run a process of its own, ending as ``python ARGV`` would."""

import os
import subprocess

import pytest

from fvr_numba.testing.forked import Forker


@pytest.fixture(scope="module")
def fk():
    with Forker(preload=("numpy",)) as f:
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
