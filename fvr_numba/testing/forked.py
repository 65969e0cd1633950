"""Fresh processes without a fresh interpreter's start: children forked from one Python that has
imported numpy, numba and fvr_numba already (about a second of CPU saved per run).

with Forker() as fk:
    r = fk.run(["-m", "fvr_numba.cli", "info", "demo"])        # like python -m fvr_numba.cli ...
    r = fk.run(["block.py"], cwd=work, env=dict(os.environ))   # like python block.py, in work/

Each run is its own process (``os.fork`` of the pre-imported parent, which has started no
thread): its own ``__main__`` namespace, working directory, environment, stdin from
``/dev/null`` and stdout/stderr captured; it ends as a Python program does (non-daemon threads
joined, ``atexit`` handlers run, ``SystemExit``'s code or 1 after an uncaught exception with
its traceback on stderr).  What it does not redo is importing the modules the parent imported
(:data:`PRELOAD`); the kernels load from the disk cache in each child as in a fresh process.
:meth:`Forker.run` answers a :class:`subprocess.CompletedProcess` and raises
:class:`subprocess.TimeoutExpired` (the child killed) like :func:`subprocess.run`.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: What the parent imports before it forks.
#: (Not ``fvr_numba.cli``: ``-m fvr_numba.cli`` runs it as ``__main__``, which runpy warns about
#: when the module is imported already.)  The environment variables that modules read at import
#: (``NUMBA_*``, ``FVR_THREADS``...) are the parent's: pass a changed one to a real subprocess.
PRELOAD = ("numpy", "scipy.fft", "scipy.special", "numba", "fvr_numba", "fvr_numba.testing.forked")

_PARENT = r"""
import importlib, json, os, sys, threading
for name in sys.argv[1:]:
    importlib.import_module(name)
assert threading.active_count() == 1, "the forking parent started a thread"
inp, out = sys.stdin.buffer, sys.stdout.buffer
out.write(b"ready\n"); out.flush()
for line in inp:
    job = json.loads(line)
    pid = os.fork()
    if pid == 0:
        from fvr_numba.testing.forked import _child
        _child(job)
    out.write(f"{pid}\n".encode()); out.flush()
    _, status = os.waitpid(pid, 0)
    out.write(f"{os.waitstatus_to_exitcode(status)}\n".encode()); out.flush()
"""


def _child(job: dict) -> None:
    """In the forked child: run the job as ``python ARGV...`` would, then leave (never returns)."""
    import atexit
    import runpy
    import threading
    import traceback

    code = 1
    try:
        os.chdir(job["cwd"])
        os.environ.clear()
        os.environ.update(job["env"])
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        for fd, path in ((1, job["stdout"]), (2, job["stderr"])):
            f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            os.dup2(f, fd)
            os.close(f)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        argv = job["argv"]
        try:
            if argv[0] == "-m":
                sys.argv = [argv[1]] + argv[2:]
                runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
            else:
                sys.argv = list(argv)
                sys.path[0] = str(Path(argv[0]).resolve().parent)
                runpy.run_path(argv[0], run_name="__main__")
            code = 0
        except SystemExit as exc:
            if exc.code is None:
                code = 0
            elif isinstance(exc.code, int):
                code = exc.code
            else:
                print(exc.code, file=sys.stderr)
                code = 1
        except BaseException:
            traceback.print_exc()
            code = 1
        threading._shutdown()  # as at the end of a program: wait for its non-daemon threads
        atexit._run_exitfuncs()
    except BaseException:
        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code & 0xFF)


class Forker:
    """One pre-imported parent Python (a subprocess) that forks a child for each :meth:`run`.

    Parameters
    ----------
    preload : sequence of str
        The modules the parent imports (default :data:`PRELOAD`).
    """

    def __init__(self, preload=PRELOAD):
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _PARENT, *preload], stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0
        )
        self._buf = b""
        try:
            line = self._line(300.0)
        except (RuntimeError, subprocess.TimeoutExpired):
            line = b""
        if line != b"ready":
            self.close()
            raise RuntimeError(f"the forking parent did not start (exit {self.proc.returncode})")
        self._tmp = tempfile.TemporaryDirectory(prefix="fvr-forked-")

    def run(self, argv, *, cwd=None, env=None, timeout: float = 600.0) -> subprocess.CompletedProcess:
        """Run ``python ARGV...`` in a forked child and wait for it.

        Parameters
        ----------
        argv : list of str
            The arguments after ``python``: ``["-m", module, ...]`` or ``[script, ...]``.
        cwd : path, optional
            The child's working directory (default: this process's).
        env : dict, optional
            The child's whole environment (default: a copy of this process's).
        timeout : float
            Seconds before the child is killed and :class:`subprocess.TimeoutExpired` raised.

        Returns
        -------
        subprocess.CompletedProcess
            ``returncode``, and ``stdout`` and ``stderr`` as text.

        Raises
        ------
        subprocess.TimeoutExpired
            When the child ran longer than ``timeout``.
        RuntimeError
            When the forking parent has died.
        """
        argv = [str(a) for a in argv]
        out, err = Path(self._tmp.name) / "stdout", Path(self._tmp.name) / "stderr"
        job = {
            "argv": argv,
            "cwd": str(cwd or os.getcwd()),
            "env": dict(os.environ) if env is None else dict(env),
            "stdout": str(out),
            "stderr": str(err),
        }
        self.proc.stdin.write(json.dumps(job).encode() + b"\n")
        self.proc.stdin.flush()
        pid = int(self._line(60.0))
        try:
            code = int(self._line(timeout))
        except subprocess.TimeoutExpired:
            os.kill(pid, signal.SIGKILL)
            self._line(60.0)
            raise subprocess.TimeoutExpired([sys.executable, *argv], timeout) from None
        read = lambda p: p.read_text(errors="replace") if p.exists() else ""  # noqa: E731
        return subprocess.CompletedProcess([sys.executable, *argv], code, read(out), read(err))

    def _line(self, timeout: float) -> bytes:
        """The parent's next line (without its newline), waiting at most ``timeout`` seconds."""
        fd = self.proc.stdout.fileno()
        deadline = time.monotonic() + timeout
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                raise subprocess.TimeoutExpired("forked child", timeout)
            chunk = os.read(fd, 4096)
            if not chunk:
                raise RuntimeError(f"the forking parent died (exit {self.proc.poll()})")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return line

    def close(self) -> None:
        """Stop the parent (its children have all been waited for)."""
        if self.proc.stdin and not self.proc.stdin.closed:
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if self.proc.stdout:
            self.proc.stdout.close()
        if hasattr(self, "_tmp"):
            self._tmp.cleanup()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
