"""Compiling the kernels ahead of use, in parallel processes that fill the shared disk cache.

:func:`warm_parallel` starts one process per group of :data:`GROUPS` (disjoint sets of kernels;
``python -m fvr_numba.kernels.warm GROUP``), each compiling its kernels into the cache folder of
:mod:`fvr_numba._jit`; the caller's own first calls then load them from the disk.  The render
group compiles the slice kernel for both storages by calling it on an empty range of tiles (no
spectrum needed), so it runs beside the prepare group instead of after it.  A marker file in the
cache folder, named by the kernels' sources and Numba's version, skips the processes once a warm
up has filled the cache.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np


def _prepare_group() -> None:
    """prepare's kernels: the service's demo settings (balanced, shading, physical spacing) and the
    tiny warm-up volume's; and those of the adaptive marks (pass 3, the marks and their encoding),
    which a small grid's prepare may rule out before running them (prep_passes._marks_ruled_out)
    but an upload's may need, the scan pass that ``fast`` runs on integer input, the
    materials map of ``materials="auto"``, and the input kernels of volumes above
    ``prep.NUMPY_MAX`` voxels (:func:`compile_prepare_inputs`)."""
    import fvr_numba as fvr
    from fvr_numba import preparation

    tiny = np.zeros((12, 10, 8), np.float32)
    tiny[3:9, 2:8, 2:6] = 1.0
    fvr.prepare(tiny, shading=True)
    fvr.prepare(tiny.astype(np.int16), shading=True, spacing=(2.0, 1.0, 1.0))
    for dt in (np.float32, np.int16):  # fast: also the scan pass (pass 0) of integer input
        preparation.run(tiny.astype(dt), preparation.configure(quality="fast", shading=True, marks="always"))
    # a materials upload's map of CT numbers into partial densities (one voxel)
    from fvr_numba import channels

    from . import pointwise

    one = np.zeros(1, np.float32)
    pointwise.materials(one, channels.material_constants(), one.copy(), one.copy(), one.copy())
    compile_prepare_inputs()


def compile_prepare_inputs(dtypes=(np.float32, np.int16)) -> None:
    """The input kernels that only volumes above ``prep.NUMPY_MAX`` voxels use (the float32
    conversion of slabs of ``dtypes``, by default the service's float32 and int16; the placement of
    a whole grid), on empty ranges."""
    from .._jit import readonly
    from . import prep

    out = np.zeros((1, 1, 1), np.float32)
    for dt in dtypes:
        prep._to_f32_part(0, 0, readonly(np.zeros((1, 1, 1), dt)), 0.0, 1.0, out)
    f64 = np.ones(1)
    prep._embed_xyz_part(0, 0, readonly(out), 0, 1, 0, 0.0, f64, f64, f64, out)


def _render_group() -> None:
    """The slice kernels (the plain views' then the depth-cued views', uint16 and uint32 storage),
    the clip kernel, the voxel models' fold, the polyenergetic transmission and the channel views'
    slice kernel, on empty or one-sample inputs."""
    from . import fold, image, poly

    for dt in (np.uint16, np.uint32):  # the plain, shaded and lit views' kernel first (previews)
        compile_extract(dt)
    for dt in (np.uint16, np.uint32):  # then the depth-cued views'
        compile_extract(dt, depth_cued=True)
    image._clip_rows(0, 0, np.zeros((1, 1, 1), np.float32), np.zeros((1, 3)), 1.0, 0.0, 0.0)
    f64, c128 = np.zeros(3), np.ones(1, np.complex128)
    # the argument types voxel_model and polychromatic pass
    fold._fold_block(
        np.zeros((2, 2), np.complex128), np.zeros((1, 1, 1), np.complex64), 0, 0, f64, f64, f64, 2, c128, c128, True
    )
    poly._transmit(0, 0, np.zeros((1, 1), np.float32), np.zeros((1, 1)), np.ones(1), np.zeros(1, np.float32))
    for dt in (np.uint16, np.uint32):  # the channel views' kernel last: the plain views' come first
        compile_extract_arrays(dt)


def compile_extract(dtype, depth_cued: bool = False) -> None:
    """Compile the slice kernel (:func:`fvr_numba.kernels.slice._extract_tiles`, or with
    ``depth_cued`` its depth-cued variant ``_extract_tiles_d``) for spectra stored as ``dtype``
    (uint16 or uint32) with the argument types ``rendering`` passes, by a call on no tile.

    Parameters
    ----------
    dtype : numpy dtype
        ``numpy.uint16`` (float16 storage) or ``numpy.uint32`` (float32 storage).
    depth_cued : bool
        Compile the variant that depth-cued views (``c1 != 0``) run.
    """
    from .._jit import readonly
    from .slice import _extract_tiles, _extract_tiles_d

    kernel = _extract_tiles_d if depth_cued else _extract_tiles

    spec = readonly(np.zeros(8, dtype))  # as _extract passes it
    i64 = np.zeros(3, np.int64)
    f64 = np.zeros(3)
    c128 = np.zeros(1, np.complex128)
    tab = np.zeros((2, 8), np.float32)
    kernel(
        0,
        0,
        spec,
        spec,
        True,
        False,
        1.0,
        1.0,
        i64,
        1,
        f64,
        f64,
        f64,
        c128,
        c128,
        tab,
        tab,
        1.0,
        3,
        False,
        0.0,
        np.float32(1.0),
        True,
        1.0,
        0.0,
        f64,
        f64,
        f64,
        f64,
        f64,
        f64,
        f64,
        np.zeros((1, 1, 1), np.complex64),
        np.zeros((1, 3), np.int64),
    )


def compile_extract_arrays(dtype) -> None:
    """Compile :func:`fvr_numba.kernels.slice_arrays._arrays_tiles` (channel views) for spectra
    stored as ``dtype`` (uint16 or uint32) with the argument types ``extraction.extract_arrays``
    passes, by a call on no tile."""
    from .._jit import readonly
    from .slice_arrays import _arrays_tiles

    base = readonly(np.zeros(8, dtype))  # as _extract_arrays passes it
    i64 = np.zeros(3, np.int64)
    f64 = np.zeros(3)
    c128 = np.zeros(1, np.complex128)
    tab = np.zeros((2, 8), np.float32)
    _arrays_tiles(
        0,
        0,
        base,
        np.zeros(1, np.int64),
        np.zeros(1, np.bool_),
        np.zeros((1, 1)),
        True,
        i64,
        1,
        f64,
        f64,
        f64,
        c128,
        c128,
        tab,
        tab,
        1.0,
        3,
        np.zeros(1),
        np.float32(1.0),
        True,
        1.0,
        0.0,
        f64,
        False,
        np.zeros((1, 1, 1), np.complex64),
        np.zeros((1, 3), np.int64),
    )


#: The groups of kernels, compiled by one process each.
GROUPS = {"prepare": _prepare_group, "render": _render_group}


def _marker() -> Path:
    import numba

    from .. import _jit

    h = hashlib.sha256(numba.__version__.encode())
    for f in sorted(Path(__file__).parent.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return Path(_jit.CACHE_DIR) / f"fvr-warm-{h.hexdigest()[:16]}.done"


def is_warm() -> bool:
    """Whether a warm-up of every group filled this cache folder (its marker is there)."""
    return _marker().exists()


def warm_parallel(groups=None, timeout: float = 900.0, then: dict | None = None) -> dict:
    """Compile the kernels of ``groups`` (default: all of :data:`GROUPS`) in one process each.

    Parameters
    ----------
    groups : list of str, optional
        Names from :data:`GROUPS`.
    timeout : float
        Seconds to wait for the processes (they are killed after).
    then : dict, optional
        ``{group: module}``: after its group's kernels, that group's process imports ``module``
        and calls its ``compile_variants()`` -- more kernels compiled by the same process instead
        of one more process competing for the cores (the test suite's variants, after the
        shorter prepare group: :func:`fvr_numba.testing.warm_suite.warm`).

    Returns
    -------
    dict
        ``{"skipped": bool, "failed": [group, ...]}``: skipped when a previous warm-up of these
        kernels filled the cache; failed lists the groups whose process did not succeed (their
        kernels then compile on first use, as without a warm-up).
    """
    names = list(GROUPS) if groups is None else list(groups)
    unknown = [g for g in [*names, *(then or {})] if g not in GROUPS]
    if unknown:
        raise ValueError(f"groups: unknown {unknown}, choose from {list(GROUPS)}")
    marker = _marker()
    if marker.exists():
        return {"skipped": True, "failed": []}
    lock = _try_lock(marker.with_suffix(".lock"))
    if lock is None:  # another process is warming this cache up: compile on first use meanwhile
        return {"skipped": True, "failed": []}
    try:
        return _run_groups(names, groups is None, marker, timeout, then or {})
    finally:
        lock.close()


def _try_lock(path: Path):
    """An open file holding an exclusive lock on ``path``, or None when another process holds it."""
    import fcntl

    try:
        fh = open(path, "a")
    except OSError:
        return None
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        return None
    return fh


def _run_groups(names, all_groups: bool, marker: Path, timeout: float, then: dict) -> dict:
    procs = {
        g: subprocess.Popen(
            [sys.executable, "-m", "fvr_numba.kernels.warm", g, *(["--then", then[g]] if g in then else [])],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for g in names
    }
    failed = []
    for g, p in procs.items():
        try:
            if p.wait(timeout=timeout) != 0:
                failed.append(g)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            failed.append(g)
    if not failed and all_groups:
        try:
            marker.write_bytes(b"")
        except OSError:
            pass
    return {"skipped": False, "failed": failed}


def main(argv=None) -> int:
    """``python -m fvr_numba.kernels.warm GROUP... [--then MODULE]``: the groups' kernels, then
    ``MODULE.compile_variants()``."""
    args = list(sys.argv[1:] if argv is None else argv)
    then = None
    if "--then" in args:
        i = args.index("--then")
        then = args[i + 1]
        del args[i : i + 2]
    for g in args:
        GROUPS[g]()
    if then is not None:
        import importlib

        importlib.import_module(then).compile_variants()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
