"""Where the first use's time goes: Numba compilation per kernel and per entry point.

Every scenario runs in a fresh subprocess with its own empty ``NUMBA_CACHE_DIR`` and ``HOME``
(cold), then once more on the cache that run filled (warm); the demo scenarios a third time with
the kernels cached but the kept demo spectrum (:mod:`fvr_numba.demo_cache`) removed.  The figure is CPU seconds,
user + sys of the subprocess and of the processes it waited for (``os.wait4``), which the other
load on the machine barely changes (the wall time is printed too, with the load average).
Inside the subprocess a ``numba.core.event`` listener times every compilation of every kernel
(exclusive of the kernels it compiles inside it, thread CPU time) and a wrapper times every load
from the disk cache, so the table says which kernel, with how many signatures, costs what.

    python -m bench.startup                      # every scenario, cold and warm
    python -m bench.startup render-demo import   # some of them
    python -m bench.startup --json bench/out/startup.json
    python -m bench.startup --child render-demo  # one scenario in this process (what the runs call)

``serve`` starts ``fvr serve`` on a free port with a fresh data directory and reports the wall
time and the CPU seconds of the server (with the warm-up processes it waited for) until
``/api/health`` first answers, and until it says ``"state": "ready"``.

Scenarios: ``import`` (``import fvr_numba``), ``render-demo`` (``fvr render demo -o x.png``),
``prepare-tiny`` (the service's warm-up volume), ``warm-service`` (the service's kernel warm-up:
:func:`fvr_numba.service.app._warm` on the demo), ``drr-demo`` (``fvr render demo --drr``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------- in the child
class _Recorder:
    """Compile and cache-load times per kernel (thread CPU seconds)."""

    def __init__(self):
        self.compiles = {}  # name -> {"n": signatures compiled, "s": exclusive seconds, "sigs": [...]}
        self.loads = {}  # name -> {"n": loads, "s": seconds}
        self._stack = []

    def install(self):
        from numba.core import caching, event

        rec = self

        class _Listener(event.Listener):
            def on_start(self, ev):
                rec._stack.append([time.thread_time(), 0.0])

            def on_end(self, ev):
                t0, inner = rec._stack.pop()
                dt = time.thread_time() - t0
                if rec._stack:
                    rec._stack[-1][1] += dt
                disp = ev.data["dispatcher"]
                name = f"{disp.py_func.__module__}.{disp.py_func.__qualname__}"
                d = rec.compiles.setdefault(name, {"n": 0, "s": 0.0, "sigs": []})
                d["n"] += 1
                d["s"] += dt - inner
                d["sigs"].append(", ".join(str(a) for a in ev.data["args"]))

        event.register("numba:compile", _Listener())
        # the reading itself, which Numba's load_overload and fvr_numba._jit's (no context
        # refresh) both call
        orig = caching.Cache._load_overload

        def load_overload(cache, sig, target_context):
            t0 = time.thread_time()
            res = orig(cache, sig, target_context)
            if res is not None:
                d = rec.loads.setdefault(cache._name, {"n": 0, "s": 0.0})
                d["n"] += 1
                d["s"] += time.thread_time() - t0
            return res

        caching.Cache._load_overload = load_overload

    def report(self) -> dict:
        return {"compiles": self.compiles, "loads": self.loads}


def _demo_volume_args(out: Path) -> list:
    return ["render", "demo", "-o", str(out)]


def _run_scenario(name: str, work: Path) -> None:
    if name == "import":
        import fvr_numba  # noqa: F401

        return
    if name in ("render-demo", "drr-demo"):
        from fvr_numba import cli

        argv = _demo_volume_args(work / "x.png") + (["--drr"] if name == "drr-demo" else [])
        with contextlib.redirect_stdout(sys.stderr):
            rc = cli.main(argv)
        if rc:
            raise SystemExit(rc)
        return
    if name == "prepare-tiny":
        import numpy as np

        import fvr_numba as fvr

        tiny = np.zeros((12, 10, 8), np.float32)
        tiny[3:9, 2:8, 2:6] = 1.0
        fvr.prepare(tiny, shading=True)
        return
    if name == "warm-service":
        from fvr_numba.service import app as sapp

        class _NoStore:
            demo_id = None

        sapp._warm(_NoStore())
        return
    raise SystemExit(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")


SCENARIOS = ("import", "render-demo", "drr-demo", "prepare-tiny", "warm-service")
#: The scenarios that keep the demo's spectrum (fvr_numba.demo_cache) in this folder of the kernel
#: cache: their warm run is repeated without it.
DEMO_SCENARIOS = ("render-demo", "drr-demo")
DEMO_FOLDER = "fvr-demo"


def _child(name: str, out_json: str | None) -> int:
    if name != "import":  # Numba configured by fvr_numba._jit before the recorder imports it, as
        import fvr_numba._jit  # noqa: F401  (in every entry point: NUMBA_OPT, the cache folder, ...)
    rec = _Recorder()
    rec.install()
    t0 = time.process_time()
    with tempfile.TemporaryDirectory() as d:
        _run_scenario(name, Path(d))
    res = rec.report()
    res["process_cpu"] = time.process_time() - t0
    text = json.dumps(res)
    if out_json:
        Path(out_json).write_text(text)
    else:
        print(text)
    return 0


# ---------------------------------------------------------------------------- in the parent
def _proc_cpu(pid: int) -> float:
    """user + sys of a live process and of the children it waited for (seconds)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    tick = os.sysconf("SC_CLK_TCK")
    return sum(int(fields[i]) for i in (11, 12, 13, 14)) / tick


def _child_env(cache: Path, home: Path) -> dict:
    """A newcomer's environment: this one with a fresh HOME and kernel cache, and Python writing
    its bytecode (a sandbox may set PYTHONDONTWRITEBYTECODE: every run would compile the sources)."""
    env = dict(os.environ)
    for k in ("XDG_CACHE_HOME", "NUMBA_CACHE_DIR", "PYTHONDONTWRITEBYTECODE"):
        env.pop(k, None)
    env.update(HOME=str(home), NUMBA_CACHE_DIR=str(cache), PYTHONPATH=str(ROOT))
    return env


def _serve(cache: Path, home: Path) -> dict:
    import socket
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = _child_env(cache, home)
    cmd = [sys.executable, "-m", "fvr_numba.cli", "serve", "--port", str(port), "--data-dir", str(home / "data")]
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=str(home), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    res = {}
    try:
        while time.perf_counter() - t0 < 900 and p.poll() is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/health", timeout=5) as r:
                    h = json.loads(r.read())
            except OSError:
                time.sleep(0.1)
                continue
            now, cpu = time.perf_counter() - t0, _proc_cpu(p.pid)
            if "listen_wall" not in res:
                res.update(listen_wall=now, listen_cpu=cpu, first_state=h.get("state"))
            if h.get("state") != "warming":
                res.update(ready_wall=now, ready_cpu=cpu, warm_seconds=h.get("warm_seconds"))
                break
            time.sleep(0.2)
    finally:
        p.terminate()
        p.wait(30)
    res.update(cpu=res.get("ready_cpu", float("nan")), wall=res.get("ready_wall", float("nan")))
    return res


def _spawn(name: str, cache: Path, home: Path, report: Path) -> dict:
    env = _child_env(cache, home)
    cmd = [sys.executable, "-m", "bench.startup", "--child", name, "--report", str(report)]
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=str(home), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = p.stderr.read()
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if p.returncode:
        raise RuntimeError(f"{name}: exit {p.returncode}\n{err.decode(errors='replace')[-2000:]}")
    res = json.loads(report.read_text())
    res.update(cpu=ru.ru_utime + ru.ru_stime, user=ru.ru_utime, sys=ru.ru_stime, wall=wall)
    return res


def _table(name: str, cold: dict, warm: dict, kernels_only: dict | None = None) -> str:
    lines = [
        f"## {name}: cold {cold['cpu']:.1f} s CPU (wall {cold['wall']:.1f} s), "
        f"warm {warm['cpu']:.2f} s CPU (wall {warm['wall']:.1f} s)"
        + (
            f", warm without the kept demo spectrum {kernels_only['cpu']:.2f} s CPU (wall {kernels_only['wall']:.1f} s)"
            if kernels_only
            else ""
        )
    ]
    comp = sorted(cold["compiles"].items(), key=lambda kv: -kv[1]["s"])
    tot = sum(d["s"] for d in cold["compiles"].values())
    lines.append(f"  compiled (cold): {sum(d['n'] for d in cold['compiles'].values())} signatures, {tot:.1f} s")
    for k, d in comp:
        if d["s"] < 0.05 and d["n"] == 1:
            continue
        lines.append(f"    {d['s']:6.2f} s  x{d['n']:<2d} {k}")
    ld = warm["loads"]
    lines.append(
        f"  loaded from the cache (warm): {sum(d['n'] for d in ld.values())} signatures, "
        f"{sum(d['s'] for d in ld.values()):.2f} s; compiled (warm): "
        f"{sum(d['n'] for d in warm['compiles'].values())}"
    )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenarios", nargs="*", help=f"from {', '.join(SCENARIOS)} (default: all)")
    ap.add_argument("--child", metavar="SCENARIO", help="run one scenario in this process (internal)")
    ap.add_argument("--report", help="(with --child) write the JSON report here")
    ap.add_argument("--json", help="write every result to this JSON file")
    ap.add_argument("--sigs", action="store_true", help="print every compiled signature")
    a = ap.parse_args(argv)
    if a.child:
        return _child(a.child, a.report)
    names = a.scenarios or list(SCENARIOS) + ["serve"]
    results = {"load": os.getloadavg(), "cores": os.cpu_count()}
    print(f"# bench.startup: load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    for name in names:
        if name == "serve":
            with tempfile.TemporaryDirectory(prefix="fvr-startup-") as d:
                d = Path(d)
                (d / "home").mkdir()
                runs = [_serve(d / "cache", d / "home") for _ in range(2)]
            results[name] = {"cold": runs[0], "warm": runs[1]}
            for tag, r in zip(("cold", "warm"), runs):
                print(
                    f"## serve ({tag}): /api/health answered after {r.get('listen_wall', float('nan')):.1f} s "
                    f"({r.get('listen_cpu', float('nan')):.1f} s CPU, state {r.get('first_state')}), ready after "
                    f"{r['wall']:.1f} s ({r['cpu']:.1f} s CPU with the warm-up processes)",
                    flush=True,
                )
            continue
        with tempfile.TemporaryDirectory(prefix="fvr-startup-") as d:
            d = Path(d)
            (d / "home").mkdir()
            cold = _spawn(name, d / "cache", d / "home", d / "cold.json")
            warm = _spawn(name, d / "cache", d / "home", d / "warm.json")
            results[name] = {"cold": cold, "warm": warm}
            if name in DEMO_SCENARIOS:  # once more with the kernels cached but not the demo's spectrum
                shutil.rmtree(d / "cache" / DEMO_FOLDER, ignore_errors=True)
                results[name]["warm_kernels_only"] = _spawn(name, d / "cache", d / "home", d / "warm2.json")
        print(_table(name, cold, warm, results[name].get("warm_kernels_only")), flush=True)
        if a.sigs:
            for k, dd in sorted(cold["compiles"].items()):
                for s in dd["sigs"]:
                    print(f"      {k}({s})")
    print(f"# load average after: {os.getloadavg()[0]:.2f}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
