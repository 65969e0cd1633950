"""A live server in a subprocess, for tests and scripts: real uvicorn on 127.0.0.1, a free port.

with LiveServer(data_dir) as srv:
    httpx.get(srv.url + "/api/health")

``LiveServer(..., nofile=256)`` starts it with that soft limit on open file descriptors
(``RLIMIT_NOFILE``), to see how it copes with running out of them.

The server is ``python -m fvr_numba.cli serve`` in a fresh interpreter, or with ``fork=True``
(the test suite's default: tests/conftest.py sets :data:`FORK`) forked (:mod:`.forked`) from
one Python per process that has imported the service already (:data:`SERVER_PRELOAD`: 1.7 of
the 2 s of CPU a fresh server takes to answer) -- unless its environment changes a variable
read at import (``NUMBA_*``...).  Either way ``srv.proc`` is the server's own process
(``pid``, ``poll``, ``wait``, ``terminate``, ``kill``).
"""

from __future__ import annotations

import atexit
import json
import os
import resource
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

from .forked import PRELOAD, Forker

#: What the servers' forking parent imports: the service, uvicorn's parts ``fvr serve`` loads,
#: and :func:`preload_server`.
SERVER_PRELOAD = (
    *PRELOAD,
    "fvr_numba.service.app",
    "uvicorn",
    "uvicorn.loops.asyncio",
    "uvicorn.protocols.http.h11_impl",
    "uvicorn.lifespan.on",
    "fvr_numba.testing.live:preload_server",
)
#: Whether servers are forked when ``LiveServer(fork=None)`` (the default): False here (the
#: benchmarks' servers are fresh interpreters), True in the test suite.
FORK = False
_FORKER: Forker | None = None
_FORKER_LOCK = threading.Lock()


def preload_server() -> None:
    """What a server does on its first requests that starts no thread: Pillow's image plugins,
    Numba's typing and lowering registries (read on the first kernel loaded from the cache)."""
    from numba.core.registry import cpu_target
    from PIL import Image

    Image.init()
    cpu_target.target_context.refresh()
    cpu_target.typing_context.refresh()


def server_forker() -> Forker:
    """This process's forking parent of servers, started on first use (closed at exit)."""
    global _FORKER
    with _FORKER_LOCK:
        if _FORKER is None or _FORKER.proc.poll() is not None:
            _FORKER = Forker(SERVER_PRELOAD)
            atexit.register(_FORKER.close)
        return _FORKER


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    def __init__(
        self,
        data_dir,
        *,
        env: dict | None = None,
        demo: bool = True,
        startup_timeout: float = 300.0,
        nofile: int | None = None,
        fork: bool | None = None,
    ):
        self.data_dir = Path(data_dir)
        self.nofile = nofile
        self.fork = FORK if fork is None else fork
        self.extra_env = dict(env or {})
        self.demo = demo
        self.startup_timeout = startup_timeout
        self.proc = None  # subprocess.Popen or forked.ForkedProcess
        self.port = None
        self.log_path = self.data_dir.parent / f"{self.data_dir.name}-server.log"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> LiveServer:
        """Start the server on a free port and wait until it is ready (not ``warming``); another
        free port when the one picked was taken meanwhile (by another process on the machine).

        Returns
        -------
        LiveServer
            ``self``.

        Raises
        ------
        RuntimeError
            When the server exits or is not ready within ``startup_timeout`` seconds.
        """
        for attempt in range(4):
            self.port = free_port()
            offset = self.log_path.stat().st_size if self.log_path.exists() else 0
            self._launch()
            if self._ready(offset, last=attempt == 3):
                return self
        raise AssertionError("unreachable")  # pragma: no cover

    def _launch(self) -> None:
        env = dict(os.environ)
        env.update(self.extra_env)
        env["FVR_DATA_DIR"] = str(self.data_dir)
        env["FVR_DEMO"] = "1" if self.demo else "0"
        argv = [
            "-m",
            "fvr_numba.cli",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--log-level",
            "warning",
        ]
        root = Path(__file__).resolve().parents[2]  # the repository (or site-packages when installed)
        forker = server_forker() if self.fork else None
        if forker is not None and forker.imports_alike(env):
            log = self.log_path
            self.proc = forker.spawn(argv, cwd=root, env=env, stdout=log, stderr=log, append=True, nofile=self.nofile)
        else:
            self._log = open(self.log_path, "ab")
            self.proc = subprocess.Popen(
                [sys.executable, *argv],
                env=env,
                stdout=self._log,
                stderr=subprocess.STDOUT,
                cwd=root,
                preexec_fn=self._limits,
            )

    def _ready(self, offset: int, last: bool) -> bool:
        """Wait for the launched server: True once ready, False when its port was taken (unless
        ``last``); a RuntimeError when it exits otherwise or does not get ready in time."""
        deadline = time.monotonic() + self.startup_timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                self.stop()
                with open(self.log_path, "rb") as fh:
                    fh.seek(offset)
                    said = fh.read().decode(errors="replace")
                if "address already in use" in said and not last:
                    return False
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{said[-4000:]}")
            try:
                with urllib.request.urlopen(self.url + "/api/health", timeout=2) as r:
                    # the server answers while it warms up: wait for the demo and the kernels
                    if r.status == 200 and json.loads(r.read()).get("state") != "warming":
                        return True
            except OSError:
                pass
            time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"server did not start within {self.startup_timeout} s:\n{self.log()}")

    def _limits(self) -> None:
        """In the child, before it runs: the descriptor limit asked for."""
        if self.nofile is not None:
            _soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
            resource.setrlimit(resource.RLIMIT_NOFILE, (min(self.nofile, hard), hard))

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-4000:]
        except OSError:
            return ""

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        if getattr(self, "_log", None):
            self._log.close()
            self._log = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
