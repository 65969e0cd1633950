"""Fresh processes without a fresh interpreter's start: children forked from one Python that has
imported numpy, numba and fvr_numba already (about a second of CPU saved per run).

with Forker() as fk:
    r = fk.run(["-m", "fvr_numba.cli", "info", "demo"])        # like python -m fvr_numba.cli ...
    r = fk.run(["block.py"], cwd=work, env=dict(os.environ))   # like python block.py, in work/
    p = fk.spawn(["-m", "fvr_numba.cli", "serve"], stdout=log)  # like subprocess.Popen: poll, wait, kill

Each run is its own process (``os.fork`` of the pre-imported parent, which has started no
thread): its own ``__main__`` namespace, working directory, environment, stdin from
``/dev/null`` and stdout/stderr captured; it ends as a Python program does (non-daemon threads
joined, ``atexit`` handlers run, ``SystemExit``'s code or 1 after an uncaught exception with
its traceback on stderr).  What it does not redo is importing the modules the parent imported
(:data:`PRELOAD`) and loading the kernel variants the disk cache held when the parent started
(:func:`load_cached_kernels`); others load from the cache (or compile) in the child as in a
fresh process.
:meth:`Forker.run` answers a :class:`subprocess.CompletedProcess` and raises
:class:`subprocess.TimeoutExpired` (the child killed) like :func:`subprocess.run`;
:meth:`Forker.spawn` starts a child and answers at once a :class:`ForkedProcess`, which waits,
polls and signals like :class:`subprocess.Popen` (several children may run at once: the parent
reaps each as it ends and reports its exit code).  When the parent's input closes (the Forker
closed, or this process gone) it kills the children still running.
"""

from __future__ import annotations

import itertools
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

#: What the parent imports before it forks ("module:function" also calls that function).
#: (Not ``fvr_numba.cli``: ``-m fvr_numba.cli`` runs it as ``__main__``, which runpy warns about
#: when the module is imported already.)  The environment variables that modules read at import
#: (:data:`IMPORT_TIME_ENV`: ``NUMBA_*``, ``OPENBLAS_*``...) are the parent's: pass a changed one to
#: a real subprocess (:meth:`Forker.imports_alike` tells).
PRELOAD = (
    "numpy",
    "scipy.fft",
    "scipy.special",
    "numba",
    "fvr_numba",
    "fvr_numba.testing.forked",
    "fvr_numba.testing.forked:load_cached_kernels",
)

#: The prefixes of the environment variables that take effect when a module is imported (Numba's
#: configuration, the BLAS and OpenMP thread counts, Python's own): a child forked from a parent
#: that imported with other values would not see them.
IMPORT_TIME_ENV = ("NUMBA_", "OPENBLAS_", "OMP_", "MKL_", "PYTHON", "LD_")

_PARENT = r"""
import importlib, json, os, select, signal, sys, threading
for name in sys.argv[1:]:
    mod, _, fn = name.partition(":")
    m = importlib.import_module(mod)
    if fn:
        getattr(m, fn)()
assert threading.active_count() == 1, "the forking parent started a thread"
wake_r, wake_w = os.pipe()
os.set_blocking(wake_r, False)
os.set_blocking(wake_w, False)
signal.signal(signal.SIGCHLD, lambda *_: None)
signal.set_wakeup_fd(wake_w)
inp, out = sys.stdin.fileno(), sys.stdout.buffer

def say(text):
    out.write(text.encode() + b"\n")
    out.flush()

say("ready")
kids, buf = set(), b""
while True:
    ready = select.select([inp, wake_r], [], [])[0]
    try:
        while os.read(wake_r, 4096):
            pass
    except BlockingIOError:
        pass
    while kids:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            break
        if pid == 0:
            break
        kids.discard(pid)
        say(f"exit {pid} {os.waitstatus_to_exitcode(status)}")
    if inp in ready:
        chunk = os.read(inp, 1 << 16)
        if not chunk:
            break
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            pid = os.fork()
            if pid == 0:
                signal.set_wakeup_fd(-1)
                signal.signal(signal.SIGCHLD, signal.SIG_DFL)
                os.close(wake_r)
                os.close(wake_w)
                from fvr_numba.testing.forked import _child
                _child(json.loads(line))
            kids.add(pid)
            say(f"pid {pid}")
for pid in kids:  # the input closed: no child outlives the Forker
    os.kill(pid, signal.SIGKILL)
for pid in kids:
    os.waitpid(pid, 0)
"""


def load_cached_kernels() -> int:
    """Load every kernel variant the disk cache holds (:mod:`fvr_numba.kernels`'s and the
    testing oracle's) into this process without running any: each child forked after it starts
    with them (0.4 s of CPU saved on a ``fvr render demo``; 0.8 s here, once).  A variant that
    does not load is left to load on first use, as in a fresh process.

    Returns
    -------
    int
        How many variants were loaded.
    """
    import importlib
    import pkgutil

    from numba.core.registry import CPUDispatcher

    from .. import kernels

    names = [f"fvr_numba.kernels.{m.name}" for m in pkgutil.iter_modules(kernels.__path__)]
    names.append("fvr_numba.testing.legacy_prepare")
    n = 0
    for name in names:
        for obj in list(vars(importlib.import_module(name)).values()):
            if not isinstance(obj, CPUDispatcher) or obj._cache is None:
                continue
            try:
                sigs = [key[0] for key in obj._cache._cache_file._load_index()]  # (Numba's own index)
            except Exception:  # noqa: BLE001 - another Numba's layout: load on first use instead
                continue
            for sig in sigs:
                try:
                    obj.compile(sig)
                    n += 1
                except Exception:  # noqa: BLE001
                    pass
    return n


def _redirect(job: dict) -> None:
    """In the child: stdin from /dev/null, stdout and stderr to the job's files (one file for
    both when they are the same path; appended to with ``append``)."""
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    mode = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if job.get("append") else os.O_TRUNC)
    for fd, key in ((1, "stdout"), (2, "stderr")):
        if fd == 2 and job["stderr"] == job["stdout"]:
            os.dup2(1, 2)
            continue
        f = os.open(job[key], mode, 0o600)
        os.dup2(f, fd)
        os.close(f)


def _child(job: dict) -> None:
    """In the forked child: run the job as ``python ARGV...`` would, then leave (never returns)."""
    import atexit
    import resource
    import runpy
    import traceback

    code = 1
    try:
        os.chdir(job["cwd"])
        os.environ.clear()
        os.environ.update(job["env"])
        if job.get("nofile") is not None:  # a soft limit on open descriptors, as asked
            _soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
            resource.setrlimit(resource.RLIMIT_NOFILE, (min(job["nofile"], hard), hard))
        _redirect(job)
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


class ForkedProcess:
    """A child started by :meth:`Forker.spawn`, handled like a :class:`subprocess.Popen`:
    ``pid``, ``returncode`` (None while it runs), :meth:`poll`, :meth:`wait`, :meth:`send_signal`,
    :meth:`terminate` and :meth:`kill`."""

    def __init__(self, forker: Forker, pid: int, args: list):
        self._forker, self.pid, self.args, self.returncode = forker, pid, args, None

    def poll(self) -> int | None:
        """The exit code once the child has ended (a negative signal number when killed), else None."""
        if self.returncode is None:
            self.returncode = self._forker._exit_code(self.pid, 0.0)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the child's end; :class:`subprocess.TimeoutExpired` after ``timeout`` seconds."""
        if self.returncode is None:
            self.returncode = self._forker._exit_code(self.pid, timeout)
            if self.returncode is None:
                raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        """Send ``sig`` to the child unless it has ended."""
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class Forker:
    """One pre-imported parent Python (a subprocess) that forks a child for each :meth:`run` or
    :meth:`spawn` (thread-safe: children may run side by side).

    Parameters
    ----------
    preload : sequence of str
        The modules the parent imports (default :data:`PRELOAD`); ``"module:function"`` also
        calls ``module.function()`` (which must start no thread).
    """

    def __init__(self, preload=PRELOAD):
        #: The environment the parent imported its modules with.
        self.environ = dict(os.environ)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _PARENT, *preload], stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0
        )
        self._buf, self._pids, self._exits, self._dead = b"", [], {}, False
        self._cond = threading.Condition()
        self._write = threading.Lock()  # one job written, and its pid read, at a time
        self._count = itertools.count()
        fd = self.proc.stdout.fileno()
        line = b""
        if select.select([fd], [], [], 300.0)[0]:
            line = os.read(fd, 6)  # the parent writes nothing after "ready\n" unasked
        if line != b"ready\n":
            self.close()
            raise RuntimeError(f"the forking parent did not start (exit {self.proc.returncode})")
        self._reader = threading.Thread(target=self._read, name="forker-reader", daemon=True)
        self._reader.start()
        self._tmp = tempfile.TemporaryDirectory(prefix="fvr-forked-")

    def _read(self) -> None:
        """The reader thread: the parent's lines ``pid N`` (a child started) and ``exit N CODE``."""
        fd, buf = self.proc.stdout.fileno(), b""
        while True:
            try:
                chunk = os.read(fd, 4096)
            except OSError:
                chunk = b""
            if not chunk:
                break
            buf += chunk
            *lines, buf = buf.split(b"\n")
            with self._cond:
                for line in lines:
                    kind, pid, *code = line.decode().split()
                    if kind == "pid":
                        self._pids.append(int(pid))
                    else:
                        self._exits[int(pid)] = int(code[0])
                self._cond.notify_all()
        with self._cond:
            self._dead = True
            self._cond.notify_all()

    def _exit_code(self, pid: int, timeout: float | None) -> int | None:
        """``pid``'s exit code, waiting at most ``timeout`` seconds (None: no limit) for it."""
        with self._cond:
            if not self._cond.wait_for(lambda: pid in self._exits or self._dead, timeout):
                return None
            if pid not in self._exits:
                raise RuntimeError(f"the forking parent died (exit {self.proc.poll()})")
            return self._exits[pid]

    def imports_alike(self, env: dict) -> bool:
        """Whether a child with environment ``env`` imports as the parent did: the same values of
        the variables read at import (:data:`IMPORT_TIME_ENV`)."""

        def at_import(e):
            return {k: v for k, v in e.items() if k.startswith(IMPORT_TIME_ENV)}

        return at_import(env) == at_import(self.environ)

    def spawn(self, argv, *, cwd=None, env=None, stdout=None, stderr=None, append=False, nofile=None):
        """Start ``python ARGV...`` in a forked child and return at once.

        Parameters
        ----------
        argv : list of str
            The arguments after ``python``: ``["-m", module, ...]`` or ``[script, ...]``.
        cwd : path, optional
            The child's working directory (default: this process's).
        env : dict, optional
            The child's whole environment (default: a copy of this process's).
        stdout, stderr : path, optional
            Files for the child's output (default: ``os.devnull``); the same path for both
            writes both to one file.
        append : bool
            Append to those files instead of truncating them.
        nofile : int, optional
            A soft limit on the child's open file descriptors (``RLIMIT_NOFILE``).

        Returns
        -------
        ForkedProcess
            The running child.

        Raises
        ------
        RuntimeError
            When the forking parent has died.
        """
        argv = [str(a) for a in argv]
        job = {
            "argv": argv,
            "cwd": str(cwd or os.getcwd()),
            "env": dict(os.environ) if env is None else dict(env),
            "stdout": str(stdout or os.devnull),
            "stderr": str(stderr or os.devnull),
            "append": bool(append),
            "nofile": nofile,
        }
        with self._write:
            with self._cond:
                n = len(self._pids)
            try:
                self.proc.stdin.write(json.dumps(job).encode() + b"\n")
                self.proc.stdin.flush()
            except (BrokenPipeError, ValueError):
                raise RuntimeError(f"the forking parent died (exit {self.proc.poll()})") from None
            with self._cond:
                self._cond.wait_for(lambda: len(self._pids) > n or self._dead, 60.0)
                if len(self._pids) <= n:
                    raise RuntimeError(f"the forking parent died (exit {self.proc.poll()})")
                pid = self._pids[n]
        return ForkedProcess(self, pid, [sys.executable, *argv])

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
        k = next(self._count)
        out, err = Path(self._tmp.name) / f"{k}.out", Path(self._tmp.name) / f"{k}.err"
        p = self.spawn(argv, cwd=cwd, env=env, stdout=out, stderr=err)
        try:
            code = p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(60.0)
            raise subprocess.TimeoutExpired(p.args, timeout) from None
        try:
            return subprocess.CompletedProcess(p.args, code, _text(out), _text(err))
        finally:
            out.unlink(missing_ok=True)
            err.unlink(missing_ok=True)

    def run_code(self, code: str, *, cwd, env=None, timeout: float = 600.0) -> subprocess.CompletedProcess:
        """Run ``python -c CODE`` in ``cwd`` in a forked child (``cwd`` first on ``sys.path``, as
        ``-c`` has it); the arguments and the answer as :meth:`run`'s."""
        k = next(self._count)
        script = Path(self._tmp.name) / f"code{k}.py"
        script.write_text(f"import sys\nsys.path.insert(0, {str(cwd)!r})\n" + code)
        try:
            return self.run([script], cwd=cwd, env=env, timeout=timeout)
        finally:
            script.unlink(missing_ok=True)

    def close(self) -> None:
        """Stop the parent (which kills any child still running)."""
        if self.proc.stdin and not self.proc.stdin.closed:
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if getattr(self, "_reader", None) is not None:
            self._reader.join(10)
        if self.proc.stdout:
            self.proc.stdout.close()
        if hasattr(self, "_tmp"):
            self._tmp.cleanup()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _text(path: Path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""
