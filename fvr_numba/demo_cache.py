"""The prepared demo spectrum kept for the next run, beside the kernel cache.

``fvr render demo`` and ``fvr turntable demo`` prepare the same built-in CT head on
every run: on a run whose kernels are cached, that prepare (its kernels loaded from the disk,
the transform, the worst-view tail prediction) was a third of the command's CPU time.
:func:`cached_prepare` keeps the spectrum in ``<kernel cache folder>/fvr-demo/`` and reads it
back on the next run with the same inputs.

A kept spectrum is used only when everything that could change what ``prepare`` computes is
the same, and is otherwise recomputed (never trusted):

* the key, the file's name: a SHA-256 of the volume's bytes, dtype and shape, ``prepare``'s
  keywords, the package's version and the text of its sources (every ``.py`` file of the
  package but the service's and the test helpers'), the versions of Python, numpy, scipy,
  Numba and llvmlite, the CPU Numba compiles for (name and features), Numba's optimisation
  level and its thread count;
* the file's own SHA-256, in its name too, checked over the whole file before it is read
  (a truncated, corrupt or edited file, header included, is recomputed and replaced), then the
  spectrum file's own checks (:meth:`fvr_numba.Spectrum.load` with ``verify=True``).

Files are written atomically (a temporary file, then a rename); the folder keeps the
:data:`KEEP` most recently used.  A folder that cannot be written only means no file is kept.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import sys
from pathlib import Path

#: The folder's name inside the kernel cache folder (:data:`fvr_numba._jit.CACHE_DIR`).
FOLDER = "fvr-demo"
#: Spectra kept in the folder (the most recently used; the others are deleted).
KEEP = 8


def cache_folder() -> Path:
    """``<kernel cache folder>/fvr-demo``: where :func:`cached_prepare` keeps spectra by default.

    Returns
    -------
    Path
    """
    from . import _jit

    return Path(_jit.CACHE_DIR) / FOLDER


@functools.lru_cache(maxsize=1)
def sources_digest() -> str:
    """SHA-256 of the package's sources (relative paths and contents of every ``.py`` file but
    those of ``service/`` and ``testing/``), and of its version.

    Returns
    -------
    str
        Hexadecimal digest.
    """
    from . import __version__

    pkg = Path(__file__).resolve().parent
    h = hashlib.sha256(__version__.encode() + b"\0")
    for p in sorted(pkg.rglob("*.py")):
        rel = p.relative_to(pkg).as_posix()
        if rel.split("/", 1)[0] in ("service", "testing"):
            continue
        h.update(rel.encode() + b"\0")
        h.update(p.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def _platform() -> dict:
    """What besides the sources may change ``prepare``'s bits: the libraries, the CPU the kernels
    are compiled for (vector widths), Numba's optimisation level and thread count."""
    import llvmlite
    import numba
    import numpy
    import scipy
    from numba.core.registry import cpu_target

    triple, cpu, features = cpu_target.target_context.codegen().magic_tuple()
    return {
        "python": sys.version,
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
        "llvmlite": llvmlite.__version__,
        "target": [triple, cpu, features],
        "opt": str(numba.config.OPT),
        "threads": int(numba.get_num_threads()),
    }


def _canonical(v):
    """A JSON-able, deterministic form of a ``prepare`` keyword's value (TypeError if none)."""
    import numpy as np

    if v is None or isinstance(v, (bool, int, str)):
        return v
    if isinstance(v, (float, np.floating)):
        return float(v).hex()
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, (tuple, list)):
        return [_canonical(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _canonical(x) for k, x in sorted(v.items())}
    from .prep_plan import Budgets

    if isinstance(v, Budgets):
        return repr(v)
    raise TypeError(f"cached_prepare: a keyword of type {type(v).__name__} cannot be part of the key")


def spectrum_key(volume, kwargs: dict) -> str:
    """The key of ``prepare(volume, **kwargs)``'s spectrum (see the module docstring).

    Parameters
    ----------
    volume : numpy.ndarray
        The (z, y, x) volume.
    kwargs : dict
        ``prepare``'s keywords: None, bool, int, float, str, tuples, lists and dicts of them,
        and :class:`fvr_numba.preparation.Budgets`.

    Returns
    -------
    str
        40 hexadecimal digits.

    Raises
    ------
    TypeError
        ``volume`` is not a numpy array, or a keyword's value has no deterministic form (an
        array, a callable).
    """
    import numpy as np

    if not isinstance(volume, np.ndarray):
        raise TypeError(f"volume must be a numpy array, got {type(volume).__name__}")
    vol = np.ascontiguousarray(volume)
    h = hashlib.sha256()
    h.update(json.dumps([vol.dtype.str, list(vol.shape)]).encode())
    h.update(memoryview(vol).cast("B"))
    h.update(json.dumps({"kwargs": _canonical(kwargs), "sources": sources_digest(), "platform": _platform()}).encode())
    return h.hexdigest()[:40]


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()[:24]


def _load(folder: Path, key: str, volume, kwargs: dict):
    """The kept spectrum of ``key`` whose file is intact, or None."""
    from .spectrum import Spectrum

    try:
        names = sorted(p for p in folder.iterdir() if p.name.startswith(key + "-") and p.suffix == ".fvr")
    except OSError:
        return None
    for path in names:
        try:
            if _file_digest(path) != path.stem[len(key) + 1 :]:
                continue
            spec = Spectrum.load(path, mmap=False, verify=True)
        except (OSError, ValueError):  # SpectrumFileError is a ValueError
            continue
        if spec.shape != tuple(volume.shape) or spec.quality != kwargs.get("quality", spec.quality):
            continue
        try:
            os.utime(path)  # most recently used: kept by the pruning
        except OSError:
            pass
        return spec
    return None


def _store(folder: Path, key: str, spec) -> Path | None:
    """Write ``spec`` as ``<key>-<its digest>.fvr`` (atomically), drop the folder's older files
    beyond :data:`KEEP`; None when the folder cannot be written."""
    tmp = folder / f".{key}.partial-{os.getpid()}.fvr"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        spec.save(tmp)
        path = folder / f"{key}-{_file_digest(tmp)}.fvr"
        os.replace(tmp, path)
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass
        return None
    try:
        kept = sorted(
            (p for p in folder.iterdir() if p.suffix == ".fvr" and not p.name.startswith(".")),
            key=lambda p: p.stat().st_mtime,
            reverse=True,
        )
        old = [p for p in kept if p != path and p.name.startswith(key + "-")] + [
            p for p in kept[KEEP:] if not p.name.startswith(key + "-")
        ]
        for p in old:
            p.unlink()
    except OSError:
        pass
    return path


def cached_prepare(volume, *, folder=None, **kwargs):
    """``prepare(volume, **kwargs)``, read from the spectrum kept by an earlier call with the same
    inputs when there is an intact one, else computed and kept (see the module docstring).

    The spectrum read back renders exactly what the fresh one does (the same arrays, encoding,
    filter, scale and spacing; its ``info`` is that of the run that computed it, timings
    included, and the warnings that run gave are not given again).

    Parameters
    ----------
    volume : numpy.ndarray
        The (z, y, x) volume (the built-in demo: the folder is meant for a few small spectra).
    folder : str or Path, optional
        Where spectra are kept (default :func:`cache_folder`).
    **kwargs
        :func:`fvr_numba.prepare`'s keywords (values as :func:`spectrum_key` takes them;
        ``progress`` and ``path`` are refused: a kept spectrum reports no progress and has its
        own file).

    Returns
    -------
    spec : Spectrum
    cached : bool
        True when read from a kept file.

    Raises
    ------
    TypeError
        As :func:`spectrum_key`, or ``progress`` / ``path`` given.
    ValueError
        As :func:`fvr_numba.prepare`.
    """
    for k in ("progress", "path"):
        if kwargs.get(k) is not None:
            raise TypeError(f"cached_prepare: {k} is not supported (a kept spectrum has its own file)")
    folder = cache_folder() if folder is None else Path(folder)
    key = spectrum_key(volume, kwargs)
    spec = _load(folder, key, volume, kwargs)
    if spec is not None:
        return spec, True
    from .preparation import prepare

    spec = prepare(volume, **kwargs)
    _store(folder, key, spec)
    return spec, False
