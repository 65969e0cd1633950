"""``prepare``: a volume's spectrum, computed once (sections 2, 4 and 5 of the paper), streamed.

:func:`prepare` validates its settings once (:func:`fvr_numba.prep_config.configure`, a frozen
:class:`~fvr_numba.prep_config.Config`) and runs the named passes of
:mod:`fvr_numba.prep_passes` (scan, transform, bands, thresholds, storage, encode, assembly)
over slabs and bands of the volume, with the sizes of :mod:`fvr_numba.prep_plan`; the table of
passes and what each holds is in :mod:`fvr_numba.prep_passes`.  Memory budgets are per call
(:class:`Budgets`), nothing is read from the environment here.

Measured (bench.big, 600 x 512 x 512 int16, balanced): 6.5-7.2 s and 2.4 GB peak RSS with the
spectrum in RAM, 1.9 GB with ``path=``; 1024^3 uint16 with ``path=``: 119 s, 1.3 GB; 256^3
int16: 0.5 s, 0.46 GB.  :func:`estimate` gives the bytes and seconds before anything is
allocated.  Values are normalised by a power of two before the FFT (exact: the stored spectrum
does not change), so every finite input whose line integrals fit in float32 is prepared right;
the others are refused with a ValueError.
"""

from __future__ import annotations

import numpy as np

from . import filters
from ._compat import _MISSING, progress_caller, renamed, warn_deprecated
from .channels import MAX_CHANNELS
from .prep_config import ADAPTIVE_DB, RESERVED_INFO, Config, configure
from .prep_passes import run
from .prep_plan import Budgets, _Plan, cost, padded_grid, smooth_len
from .spectrum import Spectrum
from .validate import check_real

__all__ = [
    "ADAPTIVE_DB",
    "RESERVED_INFO",
    "Budgets",
    "Config",
    "background_value",
    "configure",
    "estimate",
    "padded_shape",
    "prepare",
    "run",
    "smooth_len",
]


def padded_shape(shape, quality: str = "balanced") -> tuple:
    """The padded grid (Nz, Ny, Nx) that ``prepare`` uses for a volume of ``shape``.

    Parameters
    ----------
    shape : (int, int, int)
    quality : str
        A preset (its zero padding; a filter upgrade keeps it).

    Returns
    -------
    tuple of int
    """
    return padded_grid(shape, filters.make_filter(quality).sigma)


def background_value(arr: np.ndarray, background) -> float:
    """The b of f - b: 0 for None, the median of the six faces for "edge", or the number.

    Parameters
    ----------
    arr : ndarray (z, y, x)
    background : None, "edge" or a real number

    Returns
    -------
    float

    Raises
    ------
    TypeError, ValueError
        ``background`` is none of these.
    """
    if background is None:
        return 0.0
    if isinstance(background, str):
        if background != "edge":
            raise ValueError(f"background must be None, 'edge' or a number, got {background!r}")
        faces = np.concatenate(
            [
                arr[0].ravel(),
                arr[-1].ravel(),
                arr[:, 0].ravel(),
                arr[:, -1].ravel(),
                arr[:, :, 0].ravel(),
                arr[:, :, -1].ravel(),
            ]
        )
        return float(np.median(faces.astype(np.float64)))
    return check_real("background", background)


def estimate(
    shape,
    *,
    quality: str = "balanced",
    shading: bool = False,
    storage: str = "auto",
    adaptive: bool = True,
    path=None,
    input_dtype="int16",
    budgets: Budgets | None = None,
    channels: int = 1,
    dtype=_MISSING,
    out=_MISSING,
    slab_bytes=_MISSING,
) -> dict:
    """Predicted cost of ``prepare`` for a volume of ``shape`` (z, y, x), before allocating.

    Parameters
    ----------
    shape : (int, int, int)
        The volume's shape.
    quality : str
        The preset.  The bytes are those of its filter or of its upgrade
        (:data:`fvr_numba.filters.UPGRADE`, a wider halo), whichever is more: an upper bound
        whichever filter the volume gets.
    shading : bool
        With the |grad f| spectrum.
    storage : "auto" | "float16" | "float32"
        "auto" is predicted as float16 (its float32 fallback doubles ``spectrum_bytes``).
    adaptive : bool
        With the adaptive filter's passes.
    path : None, bool or path
        Anything but None / False: the spectrum is written to a file (``prepare(path=...)``)
        instead of RAM.
    input_dtype : dtype
        The volume's dtype.
    budgets : Budgets or None
        The memory budgets ``prepare`` will be given (default :class:`Budgets`).
    channels : int
        C, the channels prepared (:mod:`fvr_numba.channels`: 3 for ``materials="auto"``, K for
        ``basis=K``, one per label): C spectra (one when C = 1).
    dtype
        Deprecated spelling of ``storage``.
    out
        Deprecated spelling of ``path``.
    slab_bytes
        Deprecated: ``budgets=Budgets(slab_bytes=...)``.

    Returns
    -------
    dict
        * ``padded``: the padded grid; ``voxels``: the volume's voxel count;
        * ``peak_bytes``: the process's added peak RSS (slab buffers, in-RAM intermediates and
          the in-RAM spectrum; not the input array the caller holds, nor the ~0.2 GB of the
          interpreter and libraries);
        * ``prepare_bytes_per_voxel``: ``peak_bytes`` per voxel of the volume;
        * ``spectrum_bytes`` and ``spectrum_bytes_per_voxel``: the stored spectrum (both spectra
          with shading); ``file_bytes``: its file size (header and alignment included);
        * ``temp_bytes`` and ``temp_on_disk``: the intermediates and where they go;
        * ``seconds``: predicted wall time on this project's 2-core machine (a model fitted to
          ``python -m bench.big``; other machines scale with their FFT speed);
        * ``stages``: bytes held at each pass's peak (``peak_pass1`` ... ``peak_pass4``) and the
          sizes they are made of (slab buffers, T1, T2, in-RAM spectrum).

    Raises
    ------
    TypeError, ValueError
        A bad ``quality``, ``storage``, ``budgets`` or ``channels`` (more than
        :data:`fvr_numba.channels.MAX_CHANNELS`: the message gives the bytes it would need).
    """
    storage = renamed("estimate", "dtype", "storage", dtype, storage, default="auto")
    path = renamed("estimate", "out", "path", out, path)
    if slab_bytes is not _MISSING:
        if budgets is not None:
            raise TypeError("estimate: give budgets= only (slab_bytes= is its deprecated spelling)")
        warn_deprecated("estimate(slab_bytes=...) is deprecated: use budgets=Budgets(slab_bytes=...)")
        budgets = None if slab_bytes is None else Budgets(slab_bytes=int(slab_bytes))
    if budgets is None:
        budgets = Budgets()
    elif not isinstance(budgets, Budgets):
        raise TypeError(f"budgets must be a preparation.Budgets or None, got {type(budgets).__name__}")
    if storage not in ("auto", "float16", "float32"):
        raise ValueError(f"storage must be one of ('float16', 'float32', 'auto'), got {storage!r}")
    store = "float32" if storage == "float32" else "float16"
    itemsize = np.dtype(input_dtype).itemsize
    to_file = path is not None and path is not False
    if isinstance(channels, bool) or not isinstance(channels, (int, np.integer)) or channels < 1:
        raise ValueError(f"channels must be a positive integer, got {channels!r}")
    extra = int(channels) - 1
    # with the filter prepare may upgrade to (filters.UPGRADE: the same padded grid, a wider halo)
    # where that costs more: the bytes are then an upper bound whichever filter the volume gets
    plan = max(
        (
            _Plan(shape, f, shading, store, adaptive, budgets, to_file, itemsize, extra=extra)
            for f in (filters.make_filter(quality), filters.upgrade_filter(quality))
            if f is not None
        ),
        key=lambda p: (p.peak_bytes, p.spec_bytes),
    )
    if channels > MAX_CHANNELS:
        raise ValueError(
            f"channels: {channels}, more than {MAX_CHANNELS} (they would need about "
            f"{plan.peak_bytes / 2**30:.1f} GiB to prepare)"
        )
    return cost(plan, adaptive)


def prepare(
    volume,
    *,
    quality: str = "balanced",
    shading: bool = False,
    storage: str = "auto",
    background=None,
    adaptive_db="auto",
    spacing=(1.0, 1.0, 1.0),
    progress=None,
    path=None,
    units=None,
    bone=None,
    info: dict | None = None,
    budgets: Budgets | None = None,
    materials=None,
    labels=None,
    label_mode: str = "mask",
    label_values=None,
    basis=None,
    dtype=_MISSING,
    out=_MISSING,
) -> Spectrum:
    """Transform a volume to the frequency domain once, for rendering any number of views.

    Parameters
    ----------
    volume : array (z, y, x)
        Any real dtype (bool, integers, float32, float64); at least 2 voxels per axis, finite.
        A numpy array, an ``np.memmap`` / ``.npy`` opened with ``mmap_mode="r"``, a zarr or dask
        array, or anything with ``.shape``, ``.dtype`` and slicing: it is read slab by slab.
    quality : "fast" | "balanced" | "high"
        The (zero padding, filter width, FFT tail) of :data:`fvr_numba.filters.PRESETS`.  Where
        the aliasing error predicted from the volume's energy profiles (:mod:`fvr_numba.aliasing`)
        comes within 1 dB of the preset's bound, ``fast`` takes the stronger filter of
        :data:`fvr_numba.filters.UPGRADE` (same grid and memory; ``spec.info["filter_choice"]``).
    shading : bool
        Also prepare the |grad f| spectrum needed by ``lights=`` (doubles the memory).
    storage : "auto" | "float16" | "float32"
        Storage of the Hartley spectrum: float16 (the paper's 16-bit format, scaled by a power
        of two) or float32.  "auto" (default) predicts float16's rounding error before encoding
        (C 2^-11 ||f/h|| rms(h) / ||f||, ``python -m bench.worst_views``) and stores float32 where,
        summed with the predicted aliasing and periodised tails, it would come within 1 dB of the
        preset's bound (:data:`fvr_numba.filters.BOUND_DB`; ``spec.info["storage"]``).  The FFT
        tail (``spec.encoding.tail``) is widened likewise where content cut by the box's faces
        rings beyond the footprint (``info["tail"]``, at most 8; zoomed views: ``encoding.zoom_tails``).
    background : None | "edge" | number
        Treat the volume as f - b, so a constant background (CT air) projects to zero.
        "edge" takes b as the median of the six faces.  Default None: f as given.
    adaptive_db : "auto" | float | None
        Tolerance of the adaptive filter (eq. 16), in dB relative to the volume's energy:
        spectrum samples whose removal from the large filter keeps the bound below it are
        marked for the 1x1x1 filter.  None disables adaptive filtering.  Where at most
        :data:`fvr_numba.filters.MIN_MARKED_FRACTION` of the samples could be marked (render
        ignores the marks then), none are computed: ``spec.info["marks"]`` says whether they
        were and bounds their number (``marked_fraction`` is then 0).
    spacing : (dz, dy, dx)
        Voxel spacing (e.g. millimetres; default 1, 1, 1).  The spectrum's frequency grid is
        scaled per axis (nothing is resampled); views, pixel sizes, depth cue and gradients are
        then physical, and pixel values are line integrals in value x length.
    progress : callable(done, total, stage) or None
        Called with ``done`` a fraction of ``total`` = 1.0 and a stage name ("transform",
        "gradient", "marks", "encode", "done") as the work proceeds (from the calling thread).
    path : path or None
        Write the spectrum file there (the format of :meth:`Spectrum.save`, CRCs included;
        atomically: a temporary file beside it, renamed at the end, removed on failure) and
        return it memory-mapped, so the spectrum need not fit in RAM.  Intermediates then go to
        unlinked temporary files in the same folder.
    units : None | "hu"
        "hu": the volume holds CT numbers and is prepared for DRRs (``render(drr=True)``): the
        spectrum is that of max(HU + 1000, 0), ``bone=(threshold_hu, scale)`` optionally
        steepening it above the threshold (a pointwise map applied slab by slab as the volume
        is read); see :mod:`fvr_numba.drr`.  Recorded in ``info``.
    bone : None | (float, float)
        With ``units="hu"``: each HU above the threshold counts ``scale`` times.
    info : dict or None
        The caller's provenance (JSON-able, string keys, at most 64 KiB of JSON), merged into
        ``spec.info`` before the file is written; keys of prepare's own
        (:data:`RESERVED_INFO`) are refused.
    budgets : Budgets or None
        Memory budgets of this call (default :class:`Budgets`: 768 MiB of slab buffers, 2 GiB
        of in-RAM intermediates).
    materials : None | "auto"
        With ``units="hu"``: air / soft / bone partial densities (``spec.channels``, one pass;
        :mod:`fvr_numba.channels`).
    labels : None, an integer array of the volume's shape, or a label file
        One channel per label (those of ``label_values``, else all but 0), of ``label_mode``
    label_mode : "mask" | "value"
        the indicator (a thickness) or the volume's values inside the label.
    label_values : None or sequence of int
    basis : None, int K or K knots
        Tent channels for ``render(transfer=...)``.
    dtype
        Deprecated spelling of ``storage`` (a ``DeprecationWarning``).
    out
        Deprecated spelling of ``path`` (a ``DeprecationWarning``).

    Returns
    -------
    Spectrum
        The prepared spectrum (memory-mapped from ``path`` when given).  The numbers render
        needs besides the arrays are in ``spec.encoding``.

    Raises
    ------
    TypeError, ValueError
        A parameter of the wrong type or value (named), a volume that is not 3D, finite and real,
        or whose line integrals float32 cannot represent.
    MemoryError
        The in-RAM spectrum or intermediates cannot fit (raised before allocating; memory: see
        :func:`estimate`, measured 1.9 GB peak RSS for a 512 x 512 x 600 volume with ``path``,
        2.4 GB without; 1.3 GB for 1024^3 with ``path``).
    """
    storage = renamed("prepare", "dtype", "storage", dtype, storage, default="auto")
    path = renamed("prepare", "out", "path", out, path)
    progress = progress_caller(progress, "prepare", "fraction_stage")  # (warns here: the caller's line)
    kw = dict(quality=quality, shading=shading, storage=storage, background=background, adaptive_db=adaptive_db)
    kw.update(spacing=spacing, progress=progress, path=path, units=units, bone=bone, info=info, budgets=budgets)
    kw.update(materials=materials, labels=labels, label_mode=label_mode, label_values=label_values, basis=basis)
    return run(volume, configure(**kw))
