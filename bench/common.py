"""Shared helpers for the benchmarks: data loading, machine description, timing, output.

The one module of ``bench/`` that touches environment variables: :func:`use_repo_numba_cache`
(``NUMBA_CACHE_DIR``'s default) and :func:`run_fresh` (a child's environment, a copy of this
one with ``PYTHONPATH`` extended)."""

from __future__ import annotations

import contextlib
import datetime as _dt
import gc
import json
import os
import platform
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
OUT = ROOT / "bench" / "out"
sys.path.insert(0, str(ROOT))


def machine() -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
    except OSError:
        commit = "?"
    import numba

    return {
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "commit": commit,
    }


def load_cthead(pad_pow2: bool = False) -> np.ndarray | None:
    f = DATA / "cthead_stanford_256x256x113_uint16be_slices.tar.gz"
    if not f.exists():
        return None
    with tarfile.open(f) as t:
        v = np.stack(
            [np.frombuffer(t.extractfile(f"CThead/CThead.{i}").read(), ">u2").reshape(256, 256) for i in range(1, 114)]
        )
    v = v.astype(np.float32)
    if pad_pow2:
        out = np.zeros((256, 256, 256), np.float32)
        o = (256 - v.shape[0]) // 2
        out[o : o + v.shape[0]] = v
        return out
    return v


def paper_volume(quick: bool) -> tuple[np.ndarray, str]:
    """The volume of the core benchmarks (core, floor, peers) and its name: the CThead
    zero-padded to 256^3 as in the paper (SystemExit when ../shared/data lacks it), or the 24^3
    phantom of --quick."""
    if quick:
        return quick_volume(24), "ct_box phantom 24^3 (quick)"
    vol = load_cthead(pad_pow2=True)
    if vol is None:
        raise SystemExit("CThead not found in ../shared/data")
    return vol, "CThead 256^3 (113 slices zero-padded, voxel grid)"


def load_engine() -> np.ndarray | None:
    f = DATA / "engine_256x256x128_uint8_png_slices.tar"
    if not f.exists():
        return None
    from PIL import Image

    with tarfile.open(f) as t:
        return np.stack(
            [np.array(Image.open(t.extractfile(f"Dataset-Engine/engine.{i:03d}.png"))) for i in range(128)]
        ).astype(np.float32)


def load_teapot() -> np.ndarray | None:
    f = DATA / "teapot_256x256x178_uint8_atlas.raw.png"
    if not f.exists():
        return None
    from PIL import Image

    a = np.array(Image.open(f))[..., 3]
    return a.reshape(16, 256, 16, 256).transpose(0, 2, 1, 3).reshape(256, 256, 256)[:178].astype(np.float32)


def load_mri() -> np.ndarray | None:
    f = DATA / "mri_head_256x256x256_uint8.npz"
    if not f.exists():
        return None
    return np.load(f)["data"].astype(np.float32)


def random_views(n: int, seed: int = 0):
    import fvr_numba as fvr

    rng = np.random.default_rng(seed)
    return [fvr.View(*a) for a in rng.uniform([-180, -90, -180], [180, 90, 180], size=(n, 3))]


def median_ms(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1e3)


def save(name: str, payload: dict) -> Path:
    OUT.mkdir(parents=True, exist_ok=True)
    p = OUT / f"{name}.json"
    p.write_text(json.dumps(payload, indent=2, default=float))
    return p


def table(rows: list[dict], cols: list[str]) -> str:
    head = "| " + " | ".join(cols) + " |\n|" + "---|" * len(cols) + "\n"
    body = ""
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c, "")
            cells.append(f"{v:.3g}" if isinstance(v, float) else str(v))
        body += "| " + " | ".join(cells) + " |\n"
    return head + body


# --------------------------------------------------------------------------------------------
# Helpers of the benchmark suite (table1, peers, scaling, core); appended, nothing above changed.


def add_common_args(ap) -> None:
    """--quick (tiny synthetic volumes, the smoke test) and --out (where JSON/Markdown go)."""
    ap.add_argument("--quick", action="store_true", help="tiny synthetic sizes (smoke test, seconds)")
    ap.add_argument("--out", default=None, help=f"output folder (default {OUT})")


def out_dir(out=None) -> Path:
    p = Path(out) if out else OUT
    p.mkdir(parents=True, exist_ok=True)
    return p


def save_to(out, name: str, payload: dict, markdown: str | None = None) -> Path:
    """Write NAME.json (and NAME.md beside it when ``markdown`` is given) into ``out``."""
    d = out_dir(out)
    p = d / f"{name}.json"
    p.write_text(json.dumps(payload, indent=2, default=_json_default))
    if markdown is not None:
        (d / f"{name}.md").write_text(markdown)
    return p


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def alternate(fns: dict, rounds: int) -> dict:
    """Time every callable of ``fns`` once per round, in turn (A, B, A, B, ...), so a ratio
    between them sees the same load on a shared machine.  Returns name -> list of seconds."""
    ts = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t)
    return ts


def med_ms(seconds) -> float:
    return float(np.median(np.asarray(seconds)) * 1e3)


def verdict(value: float, target: float, le: bool = True) -> str:
    """'met' when value <= target (le) or value >= target (not le), else 'MISSED'."""
    ok = value <= target if le else value >= target
    return "met" if ok else "MISSED"


def pad_cube_pow2(vol: np.ndarray) -> np.ndarray:
    """Zero-pad (centred) to an n^3 cube, n the nearest power of two >= the largest axis."""
    n = 1 << int(np.ceil(np.log2(max(vol.shape))))
    out = np.zeros((n, n, n), dtype=vol.dtype)
    o = [(n - s) // 2 for s in vol.shape]
    out[o[0] : o[0] + vol.shape[0], o[1] : o[1] + vol.shape[1], o[2] : o[2] + vol.shape[2]] = vol
    return out


def rss_bytes() -> int:
    """Current resident set size of this process (psutil, else /proc)."""
    try:
        import psutil

        return int(psutil.Process().memory_info().rss)
    except ImportError:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def peak_rss_bytes() -> int:
    """Peak RSS of this process: VmHWM of /proc/self/status (the high-water mark of this
    process's own address space), else ``resource.getrusage`` ru_maxrss (KiB on Linux).

    ru_maxrss alone is not enough in a subprocess: Linux carries the parent's high-water mark
    over fork + exec, so a child of a big parent reports the parent's peak.  VmHWM belongs to
    the new address space, and :func:`reset_peak_rss` can restart it."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def reset_peak_rss() -> bool:
    """Restart VmHWM at the current RSS (Linux >= 4.0: write 5 to /proc/self/clear_refs)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def use_repo_numba_cache() -> None:
    """``NUMBA_CACHE_DIR`` defaults to the repository's ``.venv/numba-cache`` (where make's
    targets put it), for this process and the servers it starts; call it before ``fvr_numba``
    is imported (``fvr_numba._jit`` otherwise defaults to the user's cache folder)."""
    os.environ.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".venv" / "numba-cache"))


def run_fresh(code: str, timeout: float = 1800.0) -> dict:
    """Run ``code`` in a fresh Python subprocess (cwd = the repo root) and return the JSON it
    prints on its last stdout line.  For peak-memory measurements that no earlier allocation of
    this process can inflate."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)
    if r.returncode != 0:
        raise RuntimeError(f"subprocess failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def header_md(title: str, command: str, mach: dict) -> str:
    """A RESULTS.md section head: the title, the command that made it, machine, date, commit."""
    return (
        f"## {title}\n\n"
        f"Command: `{command}`  \n"
        f"Machine: {mach['cpu']}, {mach['cores']} cores (shared); Python {mach['python']}, numpy "
        f"{mach['numpy']}, numba {mach['numba']}  \n"
        f"Date: {mach['date']}; commit `{mach['commit']}`"
        + (
            f"; load average (1 min) at start {mach['load_start']:.2f}, at end {mach.get('load_end', float('nan')):.2f}"
            if "load_start" in mach
            else ""
        )
        + "\n\n"
    )


def fmt(v, digits: int = 3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        if not np.isfinite(v):
            return str(v)
        if abs(v) >= 1000:
            return f"{v:,.0f}"
        return f"{v:.{digits}g}"
    return str(v)


def md_table(rows: list[dict], cols: list[str], heads: list[str] | None = None) -> str:
    heads = heads or cols
    s = "| " + " | ".join(heads) + " |\n|" + "---|" * len(cols) + "\n"
    for r in rows:
        s += "| " + " | ".join(fmt(r.get(c, "")) for c in cols) + " |\n"
    return s


def quick_volume(n: int = 24, seed: int = 2) -> np.ndarray:
    """A tiny CT-like phantom for the --quick smoke runs (air 0, tissue, bone shell)."""
    from fvr_numba.testing import phantoms

    return (phantoms.ct_box((n, n, n), seed=seed) + 1000.0).astype(np.float32)


def machine_now() -> dict:
    """machine() plus the 1-minute load average now (the machine is shared: a busy start shows)."""
    m = machine()
    m["load_start"] = os.getloadavg()[0]
    return m


@contextlib.contextmanager
def frozen_heap():
    """Within it, ``gc.collect()`` scans only the objects made inside: whatever was alive before (the
    imports; in a test session, every earlier test's objects) is collected once and then kept out of
    the collector's reach (``gc.freeze``) until the end.  A benchmark that collects between its
    methods to read their memory then costs the same alone or in a long-lived process (bench.peers'
    20 collections took ~0.5 s alone and ~5 s inside the suite's worker, 2026-12-21)."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def start(quick: bool) -> dict:
    """A full run's start: wait for a quiet machine (not in --quick), then machine_now() with
    what the wait saw under ``quiet_wait``."""
    quiet = None if quick else wait_for_quiet()
    mach = machine_now()
    mach["quiet_wait"] = quiet
    return mach


def finish(mach: dict) -> dict:
    mach["load_end"] = os.getloadavg()[0]
    return mach


def _cpu_times():
    f = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    v = [int(x) for x in f]
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    return sum(v), idle


def busy_fraction(seconds: float = 1.0) -> float:
    """Fraction of all cores busy over ``seconds`` (from /proc/stat; 0 when unavailable)."""
    try:
        t0, i0 = _cpu_times()
        time.sleep(seconds)
        t1, i1 = _cpu_times()
        return 1.0 - (i1 - i0) / max(1, t1 - t0)
    except (OSError, ValueError, IndexError):
        return 0.0


def wait_for_quiet(max_wait: float = 600.0, threshold: float = 0.25, quiet_for: int = 3) -> dict:
    """The machine is shared: before timing, wait (up to ``max_wait`` s) until the cores have
    been less than ``threshold`` busy for ``quiet_for`` consecutive seconds.  Returns what it saw;
    it never fails, so a benchmark still runs (and says so) on a machine that stays busy."""
    t = time.time()
    ok = 0
    last = 0.0
    while time.time() - t < max_wait:
        last = busy_fraction(1.0)
        ok = ok + 1 if last < threshold else 0
        if ok >= quiet_for:
            return {"waited_s": round(time.time() - t, 1), "quiet": True, "busy": last}
    print(f"machine still busy ({last:.0%}) after {max_wait:.0f} s: timing anyway", flush=True)
    return {"waited_s": round(time.time() - t, 1), "quiet": False, "busy": last}


def _ticks():
    """(non-idle ticks of all cores, ticks of this process's threads) from /proc."""
    f = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    v = [int(x) for x in f]
    busy = sum(v[:8]) - v[3] - (v[4] if len(v) > 4 else 0)
    st = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
    return busy, int(st[11]) + int(st[12])  # utime + stime


def clean(block, tries: int = 4, max_other: float = 0.2, stats: dict | None = None):
    """Run ``block()`` (a timed unit of at least ~0.1 s) and return its result, repeating it (up
    to ``tries`` times) while other processes used more than ``max_other`` of the machine's
    cores during it (from /proc/stat minus this process's own ticks).  The least disturbed
    attempt is kept; ``stats`` (a dict) counts blocks, retries and still-disturbed blocks, so a
    run reports how noisy it was.  Where /proc is unavailable the block runs once."""
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    ncpu = os.cpu_count() or 1
    best = None
    for i in range(tries):  # noqa: B007 (i, the retries, is read after the loop)
        try:
            b0, s0 = _ticks()
        except (OSError, ValueError, IndexError):
            return block()
        t = time.perf_counter()
        out = block()
        wall = time.perf_counter() - t
        b1, s1 = _ticks()
        other = max(0.0, ((b1 - b0) - (s1 - s0)) / max(1e-9, wall * hz * ncpu))
        if best is None or other < best[1]:
            best = (out, other)
        if other <= max_other:
            break
    if stats is not None:
        stats["blocks"] = stats.get("blocks", 0) + 1
        stats["retries"] = stats.get("retries", 0) + i
        stats["still_disturbed"] = stats.get("still_disturbed", 0) + (best[1] > max_other)
    return best[0]
