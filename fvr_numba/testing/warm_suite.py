"""The kernel variants the test suite uses beyond the service's warm-up
(:mod:`fvr_numba.kernels.warm`), compiled into the disk cache before the tests (tests/conftest.py)
instead of one at a time inside them on a fresh clone: prepare's input kernels for every dtype
the tests feed it, whole and in one-plane slabs, float32 storage with shading, a spectrum
written to its file, the spatial renderer, and the legacy oracle's kernels.

:func:`warm` compiles them with the service's groups in two processes (on a fresh cache, after
the prepare group's kernels in its process, beside the longer render group: two processes for
the machine's two cores; from an empty cache 35.5 / 33.8 s against 37.7 / 41.7 s with a third
process, two alternated rounds).  ``python -m fvr_numba.testing.warm_suite`` compiles the
variants alone; :func:`start` starts that process unless a marker in the cache folder (named by
the sources of the kernels, of this module and of the oracle, and Numba's version) says it is
done, and :func:`finish` waits for it and writes the marker.  A variant it misses compiles on
first use, as without it.

Beside them, :func:`start_imports` imports the test modules in a process of its own where the
installed packages have no bytecode yet (``make test`` installs without it): what the suite
imports is compiled to bytecode once, there, instead of by both pytest-xdist workers at once
(``python -m fvr_numba.testing.warm_suite --imports TESTS``).
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
import tempfile
from pathlib import Path

#: The input dtypes the suite prepares (each its own specialisation of prepare's input kernels).
DTYPES = ("float64", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64", "bool")


def compile_variants() -> None:
    """Prepare and render tiny volumes the ways the suite does, compiling what they need."""
    import numpy as np

    import fvr_numba as fvr
    from fvr_numba import preparation as P

    from . import legacy_prepare, phantoms

    tiny = phantoms.corner_content((10, 12, 9), seed=1) * 100
    one_plane = P.configure(budgets=P.Budgets(slab_bytes=1), marks="always")  # read slab by slab
    for dt in DTYPES:
        x = tiny > 50 if dt == "bool" else tiny.astype(dt)
        fvr.prepare(x)
        fvr.prepare(x, quality="fast", background="edge")  # integers scanned too (pass 0)
        P.run(x, one_plane)
    f32 = tiny.astype(np.float32)
    fvr.prepare(f32, storage="float32", shading=True)
    P.run(f32, P.configure(budgets=P.Budgets(slab_bytes=1), marks="always", shading=True))
    with tempfile.TemporaryDirectory() as tmp:  # a spectrum written to its file as it is made
        fvr.prepare(f32, shading=True, path=Path(tmp) / "t.fvr")
    for vol in (f32, tiny):
        fvr.render_spatial(vol, fvr.View(30, 20, 10), (16, 16))
    from ..kernels import warm as kernel_warm

    kernel_warm.compile_prepare_inputs(("uint8", "uint16", "float64"))  # the large volumes' other conversions
    for storage in ("float16", "float32"):
        legacy_prepare.prepare(f32, shading=True, dtype=storage)


def marker() -> Path:
    """The file that says this cache folder holds the variants already."""
    import numba

    from .. import _jit

    h = hashlib.sha256(numba.__version__.encode())
    kernels = sorted((Path(__file__).parents[1] / "kernels").glob("*.py"))
    for f in [*kernels, Path(__file__), Path(__file__).with_name("legacy_prepare.py")]:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return Path(_jit.CACHE_DIR) / f"fvr-warm-suite-{h.hexdigest()[:16]}.done"


def start() -> subprocess.Popen | None:
    """Start the compiling process (None when the marker says it is done).

    Returns
    -------
    subprocess.Popen or None
        The process, for :func:`finish`.
    """
    if marker().exists():
        return None
    cmd = [sys.executable, "-m", "fvr_numba.testing.warm_suite"]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def warm(tests: Path | None = None) -> bool:
    """Compile the service's kernels and the suite's variants into the cache, in two processes
    (two cores): on a fresh cache the variants in the prepare group's process, after its kernels,
    beside the longer render group (:func:`fvr_numba.kernels.warm.warm_parallel`'s ``then``);
    when one of the two is in the cache already, what is left.

    Parameters
    ----------
    tests : Path, optional
        The test folder: its modules imported meanwhile in a third process when the packages'
        bytecode is missing (:func:`start_imports`), waited for before returning.

    Returns
    -------
    bool
        Whether the variants are in the cache (compiled now or before).
    """
    imports = start_imports(tests) if tests is not None else None
    try:
        return _warm_kernels()
    finally:
        finish(imports, mark=False)


def warm_in_background(tests: Path | None = None, timeout: float = 900.0) -> Path:
    """:func:`warm` with the kernels compiling in a thread of this process (their processes
    beside it) while this returns as soon as the test modules' imports process is done (its
    bytecode then in place): pytest-xdist's workers start and collect meanwhile, and
    :func:`wait_done` holds each before its first test until the kernels are in the cache.

    Returns
    -------
    Path
        The file written when the warm-up ends (whether it succeeded or not), also named in
        this process's environment for the workers (:func:`fvr_numba.testing.config.warm_done`).
    """
    import threading

    from . import config

    done = Path(tempfile.mkdtemp(prefix="fvr-warm-")) / "done"
    config.set_warm_done(done)
    imports = start_imports(tests) if tests is not None else None

    def run():
        try:
            _warm_kernels()
        finally:
            done.write_text("done")

    threading.Thread(target=run, name="fvr-warm", daemon=True).start()
    finish(imports, timeout=timeout, mark=False)
    return done


def remove_done() -> None:
    """Remove :func:`warm_in_background`'s done file and its folder (the controller, at the end)."""
    import shutil

    from . import config

    path = config.warm_done()
    config.set_warm_done(None)
    if path is not None:
        shutil.rmtree(path.parent, ignore_errors=True)


def wait_done(timeout: float = 900.0) -> bool:
    """Wait (at most ``timeout`` seconds) for the done file :func:`warm_in_background` named in
    the environment; True at once where there is none (no warm-up in the background)."""
    import time

    from . import config

    path = config.warm_done()
    if path is None:
        return True
    end = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > end:
            return False
        time.sleep(0.1)
    return True


def _warm_kernels() -> bool:
    from ..kernels import warm as kernel_warm

    if marker().exists() or kernel_warm.is_warm():
        extra = start()
        kernel_warm.warm_parallel()
        return finish(extra)
    res = kernel_warm.warm_parallel(then={"prepare": __name__})
    ok = not res["failed"] and not res["skipped"]
    if ok:
        _mark()
    return ok or marker().exists()


def _mark() -> None:
    try:
        marker().write_bytes(b"")
    except OSError:
        pass


def finish(proc: subprocess.Popen | None, timeout: float = 900.0, mark: bool = True) -> bool:
    """Wait for :func:`start`'s process; the marker written when it succeeded.

    Parameters
    ----------
    proc : subprocess.Popen or None
        What :func:`start` (or :func:`start_imports`) returned.
    timeout : float
        Seconds to wait before it is killed.
    mark : bool
        Write the variants' marker when it succeeded (not for :func:`start_imports`'s).

    Returns
    -------
    bool
        Whether the variants are in the cache (compiled now or before).
    """
    if proc is None:
        return True
    try:
        ok = proc.wait(timeout=timeout) == 0
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        ok = False
    if ok and mark:
        _mark()
    return ok


#: Packages the suite imports whose bytecode, when missing, says the packages were installed without
#: it (``make test``'s uv install): then :func:`start_imports` has work to do.
BYTECODE_SENTINELS = ("numba", "scipy", "hypothesis", "schemathesis", "distributed", "zarr", "playwright")


def bytecode_missing() -> bool:
    """Whether this Python writes bytecode and an installed package of the suite has none yet."""
    import importlib.util

    if sys.flags.dont_write_bytecode:
        return False
    for name in BYTECODE_SENTINELS:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            continue
        if spec is not None and spec.origin and spec.origin.endswith(".py"):
            if not Path(importlib.util.cache_from_source(spec.origin)).exists():
                return True
    return False


def start_imports(tests: Path) -> subprocess.Popen | None:
    """Import the test modules of the folder ``tests`` in a process of its own when the packages
    have no bytecode yet (:func:`bytecode_missing`): each module the suite imports is compiled
    once, there (None when there is nothing to do).

    Parameters
    ----------
    tests : Path
        The folder of the ``test_*.py`` modules (and ``conftest.py``).

    Returns
    -------
    subprocess.Popen or None
        The process, for :func:`finish` (``mark=False``).
    """
    if not bytecode_missing():
        return None
    cmd = [sys.executable, "-m", "fvr_numba.testing.warm_suite", "--imports", str(tests)]
    return subprocess.Popen(cmd, cwd=Path(tests).parent, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def import_tests(tests: Path) -> int:
    """Import every ``test_*.py`` module of ``tests`` and its ``conftest.py`` as pytest's collection
    would (a module that skips or fails to import is passed over); the number imported."""
    import importlib.util

    tests = Path(tests).resolve()
    for folder in (tests.parent, tests):
        if str(folder) not in sys.path:
            sys.path.insert(0, str(folder))
    done = 0
    for path in [tests / "conftest.py", *sorted(tests.glob("test_*.py"))]:
        spec = importlib.util.spec_from_file_location(f"_fvr_import_{path.stem}", path)
        try:
            spec.loader.exec_module(importlib.util.module_from_spec(spec))
            done += 1
        except BaseException:  # noqa: BLE001 (pytest.importorskip's Skipped is a BaseException)
            continue
    return done


if __name__ == "__main__":
    if sys.argv[1:2] == ["--imports"]:
        import_tests(Path(sys.argv[2]))
    else:
        compile_variants()
