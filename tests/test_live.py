"""fvr_numba.testing.live: servers forked from a pre-imported parent unless their environment
changes what is read at import; another port when the one picked is taken meanwhile."""

import os
import socket
import subprocess

import httpx

from fvr_numba.testing import live
from fvr_numba.testing.forked import ForkedProcess


def test_a_taken_port_is_replaced_and_the_server_forked(tmp_path, monkeypatch):
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    ports = [taken.getsockname()[1]]
    real = live.free_port
    monkeypatch.setattr(live, "free_port", lambda: ports.pop() if ports else real())
    try:
        with live.LiveServer(tmp_path / "data", demo=False) as srv:
            assert srv.port != taken.getsockname()[1]
            assert httpx.get(srv.url + "/api/health", timeout=30).json()["state"] == "ready"
            assert isinstance(srv.proc, ForkedProcess) and os.path.exists(f"/proc/{srv.proc.pid}")
            assert "address already in use" in srv.log()  # the first launch's words, in the log
        assert srv.proc.returncode is not None and not srv.alive()
    finally:
        taken.close()


def test_an_import_time_variable_gets_a_fresh_interpreter(tmp_path):
    imported_with = live.server_forker().environ  # (a copy of this process's environment)
    env = {"OMP_DISPLAY_ENV": "FALSE" if imported_with.get("OMP_DISPLAY_ENV") != "FALSE" else "false"}  # the default
    with live.LiveServer(tmp_path / "data", demo=False, env=env) as srv:
        assert isinstance(srv.proc, subprocess.Popen)
        assert httpx.get(srv.url + "/api/health", timeout=30).status_code == 200
