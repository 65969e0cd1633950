"""``prepare``: a volume's spectrum, computed once (sections 2, 4 and 5 of the paper), streamed.

The volume, its padded transform and the encoded spectrum are never held whole at float
precision: ``prepare`` runs five passes over slabs (z-planes) or bands (x-frequencies), with the
intermediates in RAM when they are small and in unlinked temporary files otherwise (plain file
I/O into slab buffers, so their pages never count in the process's RSS).  One implementation
serves every size: a small volume is one slab and one band, and a grid whose padded volume and
half transform fit the slab budget (``_Plan.whole``) is transformed whole, by one rfftn with the
Hartley spectrum written over the padded volume (no T1, no band copies).

====  =======================================================  =====================================
pass  work                                                     holds (beyond the slab buffers)
====  =======================================================  =====================================
0     scan (float input, background="edge", or a preset       the six faces ("edge"), the
      with a filter upgrade, i.e. fast): finite, min / max,    aliasing profiles (sums per
      the faces' median, the aliasing profiles -> the filter   index, 2 (nz+ny+nx) float64)
1     per input z-slab (+1 plane halo): normalise, |grad f|,   T1: the x-rfft of every plane,
      energies and the small filter's weight sums,             nz*ny*(Nx/2+1) complex64 (x2 shading)
      premultiply, pad x, rfft over x (and the aliasing       (whole: the padded volume instead)
      profiles where pass 0 did not take them)
2     per band of x-frequencies: pad z, FFT z, pad y, FFT y    T2: H for the full grid, float32
      (scipy's rfftn order), Hartley repack; max |H|, max e    (x2 shading); T1 freed
      (pair energy), sum H^2
3     per output z-slab (+2r halo) of planes 0 .. Nz/2 (e is   per thread, energy by level and
      even): e from H and its mirror planes, running max then  count by level (4096 bins each)
      min over (2r+1)^3 (fused, periodic), energy per level   (adaptive only)
      of the opening -> threshold; count per level of the
      dilation -> a bound on the number of marks
4     per output z-slab (+r halo): marks (only where the bound the spectrum: 2 (4) bytes per padded
      exceeds filters.MIN_MARKED_FRACTION: render ignores      voxel and row (x2 shading), in RAM or
      fewer), float16 (or float32) encoding with the mark      written to ``out``
      bits, x-rows with the halo
====  =======================================================  =====================================

Measured (bench.big, 600 x 512 x 512 int16, balanced): 6.5-7.2 s and 2.4 GB peak RSS with the
spectrum in RAM, 1.9 GB with ``out=``; 1024^3 uint16 with ``out=``: 119 s, 1.3 GB; 256^3 int16:
0.5 s, 0.46 GB.
:func:`estimate` gives the bytes and seconds before anything is allocated.  Values are
normalised by a power of two before the FFT (exact: the stored spectrum does not change), so
every finite input whose line integrals fit in float32 is prepared right; the others are
refused with a ValueError.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from pathlib import Path

import numpy as np
import scipy.fft as sfft

from . import aliasing, drr, filters, layout
from ._jit import parallel_section
from .kernels import prep as K
from .spectrum import Spectrum
from .streaming import BlockStore, ColumnStore, SpectrumSink, VolumeSource
from .validate import check_real, check_spacing

#: Default adaptive tolerance per quality (dB, relative to the volume's energy), see eq. 16.
ADAPTIVE_DB = {"fast": -22.0, "balanced": -45.0, "high": -65.0}
_STORAGE = ("float16", "float32", "auto")
#: float16 rounding error of an image, relative, predicted as C * 2^-11 * ||f/h|| * rms(h) / ||f||
#: (f/h the premultiplied volume, h the large filter's response; the worst of 4 views measured
#: 0.22-0.60 times the bare expression on corner, smooth, CT and real volumes, bench/RESULTS.md)
_F16_C = 0.6
_F16_MARGIN_DB = 3.0
#: Largest magnitude stored in float16 after scaling (binary16 max is 65504).
_F16_TARGET = 2.0**14
_NBINS = 4096
_WORKERS = max(1, min(4, os.cpu_count() or 1))
#: Working-set target of one pass's slab / band buffers (bytes); ``FVR_PREP_SLAB_BYTES`` overrides.
SLAB_BYTES = int(os.environ.get("FVR_PREP_SLAB_BYTES", 768 << 20))
#: Intermediates (and the in-RAM spectrum) up to this size stay in RAM (bytes).
RAM_TEMP_BYTES = int(os.environ.get("FVR_PREP_RAM_TEMP_BYTES", 2 << 30))
#: ... and the x-rfft intermediate (T1) up to this size, beside the in-RAM spectrum (bytes).
T1_RAM_BYTES = int(os.environ.get("FVR_PREP_T1_RAM_BYTES", 6 << 30))
#: Pass 1's slab buffers when the grid is transformed whole (bytes).
_WHOLE_SLAB_BYTES = 16 << 20
#: Relative energy margin between the stored threshold and rounding (binary16 rounds by < 2^-10).
_GUARD = 1.01
_FLT_MAX = float(np.finfo(np.float32).max)
_TRACE = {} if os.environ.get("FVR_PREP_TRACE") else None


class _tick:
    """Accumulates wall time per step name in _TRACE when FVR_PREP_TRACE is set (profiling)."""

    def __init__(self, name):
        self.name = name

    def __enter__(self):
        if _TRACE is not None:
            self.t = time.perf_counter()

    def __exit__(self, *a):
        if _TRACE is not None:
            _TRACE[self.name] = _TRACE.get(self.name, 0.0) + time.perf_counter() - self.t


def smooth_len(n: int, *, multiple: int = 1, odd: bool = False) -> int:
    """Smallest m >= n with only prime factors 2, 3, 5, 7 (odd: 3, 5, 7), divisible by
    ``multiple``: a fast FFT length for pocketfft."""
    m = max(1, int(n))
    while True:
        if m % multiple == 0 and (not odd or m % 2 == 1):
            r = m
            for p in (2, 3, 5, 7):
                while r % p == 0:
                    r //= p
            if r == 1:
                return m
        m += 1


def _padded_len(n: int, sigma: float) -> int:
    return smooth_len(int(math.ceil(sigma * n)), multiple=2)


def padded_shape(shape, quality: str = "balanced") -> tuple:
    """The padded grid (Nz, Ny, Nx) that ``prepare`` uses for a volume of ``shape``."""
    flt = filters.make_filter(quality)
    return tuple(_padded_len(int(n), flt.sigma) for n in shape)


def background_value(arr: np.ndarray, background) -> float:
    """The b of f - b: 0 for None, the median of the six faces for "edge", or the number."""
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


def _check_background(background):
    if background is None or (isinstance(background, str) and background == "edge"):
        return background
    if isinstance(background, str):
        raise ValueError(f"background must be None, 'edge' or a number, got {background!r}")
    return check_real("background", background)


# ----------------------------------------------------------------------------- the plan
class _Plan:
    """Sizes of one preparation: slabs, bands, stores, bytes per stage."""

    def __init__(self, shape, quality, shading, storage, adaptive, slab_bytes, out, itemsize=2, flt=None):
        self.shape = tuple(int(n) for n in shape)
        self.flt = flt if flt is not None else filters.make_filter(quality)
        self.padded = tuple(_padded_len(n, self.flt.sigma) for n in self.shape)
        nz, ny, nx = self.shape
        Nz, Ny, Nx = self.padded
        Nh = Nx // 2 + 1
        self.Nh = Nh
        self.radius = self.flt.width // 2
        self.halo = layout.halo_for(self.flt.width)
        self.stride = Nx + self.halo
        self.nspec = 2 if shading else 1
        self.adaptive = adaptive
        self.storage = storage
        b = max(1, int(slab_bytes))
        self.slab_bytes = b
        # pass 1: per input plane: source + float32 x + |grad f| + the x-padded plane + its rfft
        # (and the band copies) per spectrum
        p1 = ny * nx * (itemsize + 8) + self.nspec * ny * (Nx * 4 + Nh * 8 * 2)
        self.sz1 = max(1, min(nz, b // p1))
        # pass 2: per x-frequency column: the T1 column, z- and y-padded copies, the FFT, H and e
        p2 = nz * ny * 8 + Nz * ny * 8 + 2 * Nz * Ny * 8 + Nz * Ny * 4 * 2
        self.bw = max(1, min(Nh, b // p2))
        # passes 3, 4: per output plane: e rows and two rank-filter temporaries per spectrum, H,
        # the encoded rows
        p3 = Ny * Nx * (4 * 3 * (self.nspec if adaptive else 0) + 4 + 1) + Ny * self.stride * 4
        self.sz3 = max(1, min(Nz, b // p3))
        self.bands = [(a, min(Nh, a + self.bw) - a) for a in range(0, Nh, self.bw)]
        vox = Nz * Ny * Nx
        self.t1_bytes = self.nspec * nz * ny * Nh * 8
        self.t2_bytes = self.nspec * vox * 4
        self.temp_bytes = self.t1_bytes + self.t2_bytes
        self.item = 2 if storage == "float16" else 4
        self.spec_len = Nz * Ny * self.stride + layout.LANES
        self.spec_bytes = self.nspec * self.spec_len * self.item
        # T2 (H, read twice in each later pass) stays in RAM where it fits RAM_TEMP_BYTES beside
        # the in-RAM spectrum; T1 (written once, read once) too, else up to T1_RAM_BYTES when T2
        # is on disk anyway
        # (decided as if the spectrum were in RAM, so that out= only ever saves its bytes)
        spec_ram = 0 if out is not None else self.spec_bytes
        self.t2_on_disk = self.t2_bytes + self.spec_bytes > RAM_TEMP_BYTES
        ram = self.spec_bytes + (0 if self.t2_on_disk else self.t2_bytes)
        self.t1_on_disk = self.t1_bytes + ram > (T1_RAM_BYTES if self.t2_on_disk else RAM_TEMP_BYTES)
        self.temp_on_disk = self.t1_on_disk or self.t2_on_disk
        # a grid whose padded volume (per spectrum) and half transform fit the slab budget is
        # transformed whole: embedded in place, one rfftn, H written over the padded volume (no
        # T1, no band copies, one buffer fewer to first-touch)
        self.whole = not self.temp_on_disk and self.nspec * vox * 4 + Nz * Ny * Nh * 8 <= b
        if self.whole:
            self.bw = Nh
            self.bands = [(0, Nh)]
            # pass 1 then only reads slabs into reused buffers: small ones stay in cache
            self.sz1 = max(1, min(nz, _WHOLE_SLAB_BYTES // (ny * nx * (itemsize + 8))))
        r = self.radius
        # the buffers actually held per pass (the sizing above is a conservative bound), and the
        # peak: the largest of the passes' buffers plus the stores alive during that pass
        a1 = ny * nx * (itemsize + 8) + self.nspec * ny * (Nx * 4 + Nh * 8 * (2 if self.t1_on_disk else 1))
        a2 = Nz * ny * 8 + Nz * Ny * 8 + (Nz * Ny * 8 if self.t2_on_disk else 0)
        a3 = Ny * Nx * (4 * (2 if self.t2_on_disk else 0) + 4 + 1)
        a4 = a3 + (Ny * self.stride * self.item if out is not None else 0)
        t1 = 0 if self.t1_on_disk else self.t1_bytes
        t2 = 0 if self.t2_on_disk else self.t2_bytes
        planes = (self.sz3 + 4 * r) * self.nspec
        n2 = self.bw
        if self.whole:
            # pass 1: x and |grad f| per plane beside the padded volumes (T2's bytes: H is written
            # over them); pass 2: one half transform beside them
            a1, a2, n2 = ny * nx * (itemsize + 8), Nz * Ny * Nh * 8, 1
            t1 = 0
        self.stage_peaks = {
            "pass1": (self.sz1 + 2) * a1 + (t2 if self.whole else t1),
            "pass2": n2 * a2 + t1 + t2,
            "pass3": planes * a3 + t2,
            "pass4": planes * a4 + t2 + spec_ram,
        }
        self.work_bytes = max((self.sz1 + 2) * a1, n2 * a2, planes * a4)
        # + 15 % and 64 MiB for what the model leaves out (FFT scratch, numpy temporaries, heap
        # fragmentation): bench.big measured 7-16 % above the bare sum at 256^3 and 600x512x512
        self.peak_bytes = int(1.15 * max(self.stage_peaks.values())) + (64 << 20)


def estimate(
    shape,
    *,
    quality: str = "balanced",
    shading: bool = False,
    dtype: str = "auto",
    adaptive: bool = True,
    out: bool = False,
    input_dtype="int16",
    slab_bytes: int | None = None,
) -> dict:
    """Predicted cost of ``prepare`` for a volume of ``shape`` (z, y, x), before allocating.

    ``out`` True: the spectrum is written to a file (``prepare(..., out=path)``) instead of RAM.
    ``dtype`` "auto" is predicted as float16 (its float32 fallback doubles ``spectrum_bytes``).
    The bytes are those of the preset's filter or of its upgrade (:data:`fvr_numba.filters.UPGRADE`,
    a wider halo), whichever is more: an upper bound whichever filter the volume gets.
    Returns a dict:

    * ``padded``: the padded grid; ``voxels``: the volume's voxel count;
    * ``peak_bytes``: the process's added peak RSS (slab buffers, in-RAM intermediates and the
      in-RAM spectrum; not the input array the caller holds, nor the ~0.2 GB of the interpreter
      and libraries);
    * ``prepare_bytes_per_voxel``: ``peak_bytes`` per voxel of the volume;
    * ``spectrum_bytes`` and ``spectrum_bytes_per_voxel``: the stored spectrum (both spectra with
      shading); ``file_bytes``: its file size (header and alignment included);
    * ``temp_bytes`` and ``temp_on_disk``: the intermediates and where they go;
    * ``seconds``: predicted wall time on this project's 2-core machine (a model fitted to
      ``python -m bench.big``; other machines scale with their FFT speed);
    * ``stages``: bytes held at each pass's peak (``peak_pass1`` ... ``peak_pass4``) and the
      sizes they are made of (slab buffers, T1, T2, in-RAM spectrum).
    """
    storage = "float16" if dtype in ("auto", "float16") else "float32"
    if storage == "float32" and dtype != "float32":
        raise ValueError(f"dtype must be one of {_STORAGE + ('auto',)}, got {dtype!r}")
    itemsize = np.dtype(input_dtype).itemsize
    # with the filter prepare may upgrade to (filters.UPGRADE: the same padded grid, a wider halo)
    # where that costs more: the bytes are then an upper bound whichever filter the volume gets
    plan = max(
        (
            _Plan(
                shape, quality, shading, storage, adaptive, slab_bytes or SLAB_BYTES, "x" if out else None, itemsize, f
            )
            for f in (filters.make_filter(quality), filters.upgrade_filter(quality))
            if f is not None
        ),
        key=lambda p: (p.peak_bytes, p.spec_bytes),
    )
    nvox = int(np.prod(plan.shape))
    Nvox = int(np.prod(plan.padded))
    file_bytes = SpectrumSink._HEADER_RESERVE + plan.nspec * (-(-plan.spec_len * plan.item // 4096) * 4096)
    # seconds: per padded voxel and spectrum (memory-bound passes and FFTs, page-cache I/O
    # included), plus what the temp and spectrum files write beyond what the page cache absorbs
    written = (
        (plan.t1_bytes if plan.t1_on_disk else 0)
        + (plan.t2_bytes if plan.t2_on_disk else 0)
        + (plan.spec_bytes if out else 0)
    )
    fast = min(written, _CACHE_ABSORBS)
    seconds = (
        plan.nspec * Nvox * _SEC_PER_VOXEL * (1.0 if adaptive else _NO_MARKS_FACTOR)
        + fast / _WRITE_CACHED
        + (written - fast) / _WRITE_DISK
    )
    return {
        "shape": list(plan.shape),
        "padded": list(plan.padded),
        "voxels": nvox,
        "peak_bytes": int(plan.peak_bytes),
        "prepare_bytes_per_voxel": plan.peak_bytes / nvox,
        "spectrum_bytes": int(plan.spec_bytes),
        "spectrum_bytes_per_voxel": plan.spec_bytes / nvox,
        "file_bytes": int(file_bytes),
        "temp_bytes": int(plan.temp_bytes),
        "temp_on_disk": bool(plan.temp_on_disk),
        "seconds": float(seconds),
        "stages": {
            **{f"peak_{k}": int(v) for k, v in plan.stage_peaks.items()},
            "slab_buffers": int(plan.work_bytes),
            "t1_x_rfft": int(plan.t1_bytes),
            "t2_hartley_and_energy": int(plan.t2_bytes),
            "spectrum_in_ram": 0 if out else int(plan.spec_bytes),
        },
    }


# time model (fitted to python -m bench.big on this project's 2-core machine, bench/RESULTS.md:
# 20 ns per padded voxel at 600 x 512 x 512 with the intermediates in RAM or in the page cache
# (256^3: 15 ns); 1024^3's 18 GB of temp and spectrum writes run at disk speed beyond the first
# few GB; without adaptive filtering pass 3 (~18 % of the work) is not run)
_SEC_PER_VOXEL = 20e-9
_NO_MARKS_FACTOR = 0.8
_CACHE_ABSORBS = 3e9
_WRITE_CACHED = 1.5e9
_WRITE_DISK = 0.18e9


def _available_bytes() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


# ----------------------------------------------------------------------------- passes
class _Scan:
    lo = math.inf
    hi = -math.inf
    faces = None


def _scan(src: VolumeSource, want_faces: bool, planes: int, prof=None) -> _Scan:
    """Pass 0: finiteness, min and max, the faces (for background="edge") and the aliasing
    predictor's axis profiles (``prof``, an :class:`fvr_numba.aliasing.AxisProfiles`)."""
    sc = _Scan()
    faces = []
    nz = src.shape[0]
    for z0 in range(0, nz, planes):
        z1 = min(nz, z0 + planes)
        a = src.read(z0, z1)
        res = np.empty((z1 - z0, 3))
        with parallel_section():
            K._scan_slab(a, res)
        if prof is not None:
            prof.add(a, z0)
        if src.is_float and (res[:, 2] != 1.0).any():
            bad = "NaN" if (res[:, 2] == 0.0).any() else "Inf"
            raise ValueError(f"volume contains {bad} values; replace them before preparing")
        sc.lo = min(sc.lo, float(res[:, 0].min()))
        sc.hi = max(sc.hi, float(res[:, 1].max()))
        if want_faces:
            faces.extend(f.astype(np.float64) for f in src.faces(a, z0))
        src.release(z0, z1)
    if want_faces:
        sc.faces = np.concatenate(faces)
    return sc


def _dtype_range(dt: np.dtype):
    if dt == np.bool_:
        return 0.0, 1.0
    info = np.iinfo(dt)
    return float(info.min), float(info.max)


class _Spec1:
    """What the passes gather for one spectrum (the volume's, or |grad f|'s)."""

    def __init__(self, name):
        self.name = name
        self.t1 = None
        self.padded = None  # the whole padded volume (plan.whole), then H in place
        self.hs = None
        self.energy = 0.0
        self.hmax = 0.0
        self.emax = 0.0
        self.h2 = 0.0
        self.thr = 0.0
        self.ones = False  # a zero spectrum: every sample marked (as before)
        self.mark_bound = None  # pass 3: at most this many samples can be marked


_THP_LOCK = threading.Lock()
_THP_USERS = [0, None]


@contextlib.contextmanager
def _no_hugepages():
    """numpy's transparent-huge-page advice off while preparing (restored after; counted across
    threads).  prepare allocates and first touches gigabytes of fresh buffers; on this project's
    machine a huge-page fault that must compact memory ran the first touch at 0.5 GB/s instead of
    2.2 GB/s with 4 KiB pages, and made prepare's time vary by 2x (bench/RESULTS.md)."""
    setter = getattr(getattr(getattr(np, "_core", None), "multiarray", None), "_set_madvise_hugepage", None)
    if setter is None:
        yield
        return
    with _THP_LOCK:
        if _THP_USERS[0] == 0:
            _THP_USERS[1] = setter(False)
        _THP_USERS[0] += 1
    try:
        yield
    finally:
        with _THP_LOCK:
            _THP_USERS[0] -= 1
            if _THP_USERS[0] == 0:
                setter(bool(_THP_USERS[1]))


def prepare(
    volume,
    *,
    quality: str = "balanced",
    shading: bool = False,
    dtype: str = "auto",
    background=None,
    adaptive_db="auto",
    spacing=(1.0, 1.0, 1.0),
    progress=None,
    out=None,
    units=None,
    bone=None,
    _slab_bytes: int | None = None,
    _marks: str = "auto",
) -> Spectrum:
    """Transform a volume to the frequency domain once, for rendering any number of views.

    Parameters
    ----------
    volume : array (z, y, x)
        Any real dtype (bool, integers, float32, float64); at least 2 voxels per axis, finite.
        A numpy array, an ``np.memmap`` / ``.npy`` opened with ``mmap_mode="r"``, a zarr or dask
        array, or anything with ``.shape``, ``.dtype`` and slicing: it is read slab by slab.
    quality : "fast" | "balanced" | "high"
        The (zero padding, filter width) pair, see :data:`fvr_numba.filters.PRESETS`.  The
        filter's aliasing error is predicted from the volume's per-axis energy profiles before
        the filter is fixed (:mod:`fvr_numba.aliasing`); where it would come within 1 dB (``aliasing.MARGIN_DB``) of the
        preset's bound (content at the box's corners), ``fast`` takes the stronger filter of
        :data:`fvr_numba.filters.UPGRADE` (the same padded grid and memory).  The prediction and
        the filter used are in ``spec.info["filter_choice"]``.
    shading : bool
        Also prepare the |grad f| spectrum needed by ``lights=`` (doubles the memory).
    dtype : "auto" | "float16" | "float32"
        Storage of the Hartley spectrum.  float16 (the paper's 16-bit format, 2 bytes per padded
        voxel) is scaled by a power of two so nothing overflows; its rounding error grows with
        content near the box's faces and corners (where the premultiplier 1/h is large).
        "auto" (default) predicts that error before encoding (C 2^-11 ||f/h|| rms(h) / ||f||)
        and stores float32 where it would come within 3 dB of the preset's accuracy
        (:data:`fvr_numba.filters.BOUND_DB`); the choice and the prediction are in
        ``spec.info["storage"]``.  An explicit "float16" or "float32" is honoured.
    background : None | "edge" | number
        Treat the volume as f - b, so a constant background (CT air) projects to zero.
        "edge" takes b as the median of the six faces.  Default None: f as given.
    spacing : (dz, dy, dx)
        Voxel spacing (e.g. millimetres; default 1, 1, 1).  The spectrum's frequency grid is
        scaled per axis (nothing is resampled); views, pixel sizes, depth cue and gradients are
        then physical, and pixel values are line integrals in value x length.
    adaptive_db : "auto" | float | None
        Tolerance of the adaptive filter (eq. 16), in dB relative to the volume's energy:
        spectrum samples whose removal from the large filter keeps the bound below it are
        marked for the 1x1x1 filter.  None disables adaptive filtering.  Where at most
        :data:`fvr_numba.filters.MIN_MARKED_FRACTION` of the samples could be marked (render
        ignores the marks then), none are computed: ``spec.info["marks"]`` says whether they
        were and bounds their number (``marked_fraction`` is then 0).
    progress : callable(fraction, stage) or None
        Called with a fraction in [0, 1] and a stage name ("transform", "gradient", "marks",
        "encode", "done") as the work proceeds (from the calling thread).
    out : path or None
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

    Memory: see :func:`estimate` (measured 1.9 GB peak RSS for a 512 x 512 x 600 volume with
    ``out``, 2.4 GB without; 1.3 GB for 1024^3 with ``out``).  Raises MemoryError before allocating
    when the in-RAM spectrum or intermediates cannot fit, ValueError for volumes whose line
    integrals float32 cannot represent.

    Returns
    -------
    Spectrum
        The prepared spectrum (memory-mapped from ``out`` when given).

    Raises
    ------
    TypeError, ValueError
        A parameter of the wrong type or value (named), a volume that is not 3D, finite and real,
        or whose line integrals float32 cannot represent.
    MemoryError
        The in-RAM spectrum or intermediates cannot fit (raised before allocating).
    """
    with _no_hugepages():
        return _prepare(
            volume,
            quality,
            shading,
            dtype,
            background,
            adaptive_db,
            spacing,
            progress,
            out,
            _slab_bytes,
            units,
            bone,
            _marks,
        )


def _prepare(
    volume,
    quality,
    shading,
    dtype,
    background,
    adaptive_db,
    spacing,
    progress,
    out,
    _slab_bytes,
    units=None,
    bone=None,
    _marks="auto",
):
    t_start = time.perf_counter()
    if units is not None or bone is not None:  # CT numbers -> HU + 1000 for DRRs, read lazily (fvr_numba.drr)
        volume, background = drr.prepare_volume(volume, units, bone, background)
    src = VolumeSource(volume)
    if not isinstance(quality, str):
        raise TypeError(f"quality must be a string, got {quality!r}")
    flt = filters.make_filter(quality)
    if dtype not in _STORAGE:
        raise ValueError(f"dtype must be one of {_STORAGE}, got {dtype!r}")
    if not isinstance(shading, (bool, np.bool_)):
        raise TypeError(f"shading must be True or False, got {shading!r}")
    shading = bool(shading)
    if isinstance(adaptive_db, str):
        if adaptive_db != "auto":
            raise ValueError(f"adaptive_db must be 'auto', a number of dB (< 0) or None, got {adaptive_db!r}")
        tol_db = ADAPTIVE_DB[quality]
    elif adaptive_db is None:
        tol_db = None
    else:
        tol_db = check_real("adaptive_db", adaptive_db, hi=0.0)
    sp = check_spacing(spacing)
    if progress is not None and not callable(progress):
        raise TypeError(f"progress must be callable or None, got {progress!r}")
    bg = _check_background(background)
    out_path = None if out is None else Path(out)
    if out_path is not None and not out_path.parent.is_dir():
        raise ValueError(f"out: folder {str(out_path.parent)!r} does not exist")
    adaptive = tol_db is not None
    plan = _Plan(
        src.shape,
        quality,
        shading,
        "float32" if dtype == "float32" else "float16",
        adaptive,
        _slab_bytes or SLAB_BYTES,
        out_path,
        src.dtype.itemsize,
    )
    _check_room(plan, out_path)

    def report(frac, stage):
        if progress is not None:
            progress(min(1.0, max(0.0, frac)), stage)

    report(0.0, "transform")
    # ---------------------------------------------------------------- pass 0: range and background
    nz, ny, nx = plan.shape
    need_scan = src.is_float or bg == "edge"
    # the aliasing predictor's profiles: in pass 0 where a stronger filter may be chosen (it must
    # be fixed before pass 1's premultiplier) or where pass 0 runs anyway, else in pass 1
    up = filters.upgrade_filter(quality)
    prof = None
    if need_scan or up is not None:
        prof = aliasing.AxisProfiles(plan.shape, None if bg == "edge" else (0.0 if bg is None else bg))
        sc = _scan(src, bg == "edge", plan.sz1, prof)
    if need_scan:
        lo, hi = sc.lo, sc.hi
        offset = float(np.median(sc.faces)) if bg == "edge" else (0.0 if bg is None else bg)
    else:
        lo, hi = _dtype_range(src.dtype)
        offset = 0.0 if bg is None else bg
    bound = filters.BOUND_DB.get(quality, -40.0)
    alias_db = None
    if prof is not None:
        alias_db = aliasing.predict_db(prof.energies(offset), plan.shape, plan.padded, flt)
        if up is not None and alias_db > bound - aliasing.MARGIN_DB:
            plan = _Plan(
                src.shape, quality, shading, plan.storage, adaptive, plan.slab_bytes, out_path, src.dtype.itemsize, up
            )
            _check_room(plan, out_path)
    filter_choice = {"predicted_db": None, "bound_db": bound, "preset_filter": flt.name}
    flt = plan.flt
    M = max(hi - offset, offset - lo, 0.0)  # max |f - b| (a bound for integer input)
    if M * min(sp) > _FLT_MAX:
        # a ray through the largest voxel along its shortest side already integrates beyond float32
        raise ValueError(
            f"volume values up to |f - b| = {M:.3g} give line integrals of at least {M * min(sp):.3g} (value x "
            f"length), beyond float32's range (3.4e38) in which images are computed; scale the volume down"
        )
    diag = math.sqrt(sum((n * s) ** 2 for n, s in zip(plan.shape, sp)))
    if 0 < M and M * diag < 2.0**-149:
        raise ValueError(
            f"volume values up to |f - b| = {M:.3g} give line integrals below {M * diag:.3g}, under float32's "
            f"smallest value (1.4e-45) in which images are computed (every pixel would be 0); scale the volume up"
        )
    e = math.frexp(M)[1] if M > 0 else 0
    norm = math.ldexp(1.0, -e)  # g = (f - b) * norm has max |g| in [0.5, 1)
    # f - b: after the float32 conversion (as before, exact for the dtypes float32 holds), or
    # before it for those it does not (64-bit floats, 32/64-bit integers), so that a large b
    # cannot swallow the variation
    pre = (src.dtype.kind == "f" and src.dtype.itemsize > 4) or (src.dtype.kind in "iu" and src.dtype.itemsize >= 4)
    b_sub = offset if pre else 0.0
    off_n = (offset - b_sub) * norm
    # |grad g| <= 2 sqrt(3) / min(spacing): normalised too where the spacing would overflow it
    gb = 2.0 * math.sqrt(3.0) / min(sp)
    eg = 0 if 2.0**-60 < gb < 2.0**60 else math.frexp(gb)[1]
    gnorm = math.ldexp(1.0, -eg)
    # render computes in units of 2^k when the physical values are far from 1 (rendering._execute)
    F = float(np.prod(sp)) / min(sp) ** 2
    k_exp = 0 if (M == 0 or 2.0**-40 <= M * F <= 2.0**40) else math.frexp(M * F)[1]

    Nz, Ny, Nx = plan.padded
    r = plan.radius
    need_g = shading or adaptive
    prof = aliasing.AxisProfiles(plan.shape, off_n) if alias_db is None else None  # else pass 1 adds
    pz = filters.premultiplier(nz, Nz, flt)
    py = filters.premultiplier(ny, Ny, flt)
    px = filters.premultiplier(nx, Nx, flt)
    rz, ry, rx = [
        np.sinc((np.arange(n, dtype=np.float64) - n // 2) / N) / filters.phi_hat((np.arange(n) - n // 2) / N, flt)
        for n, N in zip(plan.shape, plan.padded)
    ]
    tmpdir = (str(out_path.parent) if out_path is not None else _default_tmp()) if plan.temp_on_disk else None
    t1dir = tmpdir if plan.t1_on_disk else None
    t2dir = tmpdir if plan.t2_on_disk else None
    specs = [_Spec1("data")] + ([_Spec1("grad")] if shading else [])
    sink = None
    pool = _Pool()
    try:
        for s in specs:
            if plan.whole:
                s.padded = np.empty(plan.padded, np.float32)
            else:
                s.t1 = BlockStore(nz, ny, [w for _, w in plan.bands], np.complex64, t1dir)
        # ------------------------------------------------------------ pass 1: z-slabs, rfft over x
        sums = np.zeros((nz, 4))
        sz1 = plan.sz1
        for z0 in range(0, nz, sz1):
            z1 = min(nz, z0 + sz1)
            r0, r1 = (max(0, z0 - 1), min(nz, z1 + 1)) if need_g else (z0, z1)
            with _tick("p1 read"):
                a = src.read(r0, r1)
            x = pool.get("x", a.shape, np.float32)
            with parallel_section(), _tick("p1 to_f32"):
                K._to_f32(a, b_sub, norm, x)
            del a
            src.release(r0, r1)
            l0 = z0 - r0
            m = z1 - z0
            # |grad f| is stored only for the gradient spectrum (adaptive needs only its sums)
            gm = pool.get("gm", (m, ny, nx), np.float32) if shading else np.empty((1, 1, 1), np.float32)
            if prof is not None:  # the predictor's profiles of (f - b) norm (x - off_n)
                with _tick("p1 prof"):
                    prof.add(x, z0, l0, m)
            with parallel_section(), _tick("p1 stats"):
                K._slab_stats(
                    x,
                    l0,
                    r0,
                    nz,
                    float(sp[0]),
                    float(sp[1]),
                    float(sp[2]),
                    gnorm,
                    off_n,
                    rz[z0:z1],
                    ry,
                    rx,
                    need_g,
                    shading,
                    gm,
                    sums[z0:z1],
                )
            for s, vol, off, ll in ((specs[0], x, off_n, l0),) + (((specs[1], gm, 0.0, 0),) if shading else ()):
                if plan.whole:
                    with parallel_section(), _tick("p1 embed"):
                        K._embed_xyz(vol, ll, m, z0, off, pz, py, px, s.padded)
                    continue
                buf = pool.get("embed", (m, ny, Nx), np.float32)
                with parallel_section():
                    K._embed_x(vol, ll, z0, off, pz, py, px, buf)
                G1 = sfft.rfft(buf, axis=-1, workers=_WORKERS)
                del buf
                if z0 == 0 and m == nz and s.t1.in_ram:
                    s.t1.arr = G1  # one slab: the rfft's own output is T1
                else:
                    s.t1.write_all(z0, G1)
                del G1
            del x, gm
            report(0.3 * z1 / nz, "transform")
        if plan.whole:  # the padding planes
            for s in specs:
                s.padded[nz - nz // 2 : Nz - nz // 2] = 0.0
        t_pass = {"pass0_1": time.perf_counter() - t_start}
        if prof is not None:
            alias_db = aliasing.predict_db(prof.energies(off_n), plan.shape, plan.padded, flt)
        filter_choice.update(
            predicted_db=round(alias_db, 2) if math.isfinite(alias_db) else None,
            filter=flt.name,
            upgraded=flt != filters.make_filter(quality),
        )
        pool.bufs.clear()  # (each pass's buffers go: retained, they added ~0.7 GB at 600 x 512 x 512)
        specs[0].energy = float(sums[:, 0].sum())
        if shading:
            specs[1].energy = float(sums[:, 1].sum())
        c_small = 1.0
        if adaptive:
            s1, s2 = float(sums[:, 2].sum()), float(sums[:, 3].sum())
            c_small = s1 / s2 if s2 > 0 else 1.0
        hd = filters.hd_max_3d(plan.shape, plan.padded, flt, c_small)
        # ------------------------------------------------------------ pass 2: bands, FFT z and y
        ccx = Nx // 2
        cols = []
        for a_, w_ in plan.bands:
            wp = max(0, min(a_ + w_, Nx - ccx) - a_)
            hi_m, lo_m = min(a_ + w_ - 1, ccx), max(a_, 1)
            wn = max(0, hi_m - lo_m + 1)
            cols.append((ccx + a_, wp, ccx - hi_m, wn))
        col_list = []
        for ixp, wp, ixn, wn in cols:
            if wp:
                col_list.append((ixp, wp))
            if wn:
                col_list.append((ixn, wn))
        cy, cz = ny // 2, nz // 2
        for si, s in enumerate(specs):
            stage = "transform" if si == 0 else "gradient"
            report(0.3 + 0.3 * si / len(specs), stage)
            if plan.whole:
                with _tick("p2 rfftn"):
                    G = sfft.rfftn(s.padded, workers=_WORKERS, overwrite_x=True)
                s.hs = ColumnStore(plan.padded, col_list, np.float32, arr=s.padded)  # H over the volume
                s.padded = None
                ixp, wp, ixn, wn = cols[0]
                ext = np.zeros((Nz, 3))
                with parallel_section(), _tick("p2 hartley"):
                    K._hartley_band(
                        G,
                        0,
                        Nx,
                        ccx,
                        s.hs.arr[:, :, ixp : ixp + wp],
                        ixn,
                        s.hs.arr[:, :, ixn : ixn + wn],
                        adaptive,
                        ext,
                    )
                del G
                s.hmax = float(ext[:, 0].max())
                s.h2 = float(ext[:, 2].sum())
                s.emax = float(ext[:, 1].max())
                report(0.3 + 0.3 * (si + 1) / len(specs), stage)
                continue
            s.hs = ColumnStore(plan.padded, col_list, np.float32, t2dir)
            ci = 0
            for j, (a_, w_) in enumerate(plan.bands):
                with _tick("p2 zpad"):
                    zb = pool.get("zb", (Nz, ny, w_), np.complex64)
                    zb[nz - cz : Nz - cz] = 0
                    if s.t1.in_ram:
                        blk = s.t1.read(j, 0, nz)
                        zb[Nz - cz :] = blk[:cz]
                        zb[: nz - cz] = blk[cz:]
                        del blk
                    else:  # read straight into the padded buffer's two runs of planes
                        s.t1.read(j, 0, cz, zb[Nz - cz :])
                        s.t1.read(j, cz, nz, zb[: nz - cz])
                    s.t1.drop(j)
                with _tick("p2 fft z"):
                    zb = sfft.fft(zb, axis=0, overwrite_x=True, workers=_WORKERS)
                with _tick("p2 ypad"):
                    yb = pool.get("yb", (Nz, Ny, w_), np.complex64)
                    yb[:, ny - cy : Ny - cy] = 0
                    yb[:, Ny - cy :] = zb[:, :cy]
                    yb[:, : ny - cy] = zb[:, cy:]
                    del zb
                with _tick("p2 fft y"):
                    G = sfft.fft(yb, axis=1, overwrite_x=True, workers=_WORKERS)
                    del yb
                ixp, wp, ixn, wn = cols[j]
                if s.hs.arr is not None:  # in RAM: straight into the store's columns
                    pos, neg = s.hs.arr[:, :, ixp : ixp + wp], s.hs.arr[:, :, ixn : ixn + wn]
                else:
                    pos = pool.get("pos", (Nz, Ny, wp), np.float32)
                    neg = pool.get("neg", (Nz, Ny, wn), np.float32)
                ext = np.zeros((Nz, 3))
                with parallel_section(), _tick("p2 hartley"):
                    K._hartley_band(G, a_, Nx, ccx, pos, ixn, neg, adaptive, ext)
                del G
                s.hmax = max(s.hmax, float(ext[:, 0].max()))
                s.h2 += float(ext[:, 2].sum())
                s.emax = max(s.emax, float(ext[:, 1].max()))
                with _tick("p2 store"):
                    for arr_h, w in ((pos, wp), (neg, wn)):
                        if w:
                            if s.hs.arr is None:
                                s.hs.write(ci, arr_h)
                            ci += 1
                del pos, neg
                report(0.3 + 0.3 * (si + (j + 1) / len(plan.bands)) / len(specs), stage)
            s.t1.close()
            s.t1 = None
        t_pass["pass2"] = time.perf_counter() - t_start - sum(t_pass.values())
        pool.bufs.clear()
        # ------------------------------------------------------------ pass 3: thresholds
        N3 = float(Nz * Ny * Nx)
        if adaptive:
            report(0.6, "marks")
            for si, s in enumerate(specs):
                budget = (10.0 ** (tol_db / 20.0)) ** 2 * s.energy * N3 / max(hd, 1e-12) ** 2
                if s.emax <= 0.0:
                    s.thr, s.ones = 0.0, True
                    continue
                hi_l = math.log2(s.emax) + 1.0
                lo_l = hi_l - 160.0
                step = (hi_l - lo_l) / _NBINS
                # per chunk of planes (one per thread): energy by level of L2, count by level of L
                acc = np.zeros((_chunks(Nz), 4, _NBINS))
                cnt = np.zeros((_chunks(Nz), K._N_CELLS), np.int64)
                # e, and so its opening, is even: e(-k) = e(k) exactly, k -> -k maps plane iz to
                # Nz - iz (planes 0 and Nz/2 onto themselves; Nz is even) and the (2r+1)^3 windows
                # onto windows.  Planes 0 .. Nz/2 are filtered, planes 1 .. Nz/2 - 1 count twice.
                half = Nz // 2 + 1
                tab = K._bin_table(lo_l, 1.0 / step, _NBINS)
                for z0 in range(0, half, plan.sz3):
                    z1 = min(half, z0 + plan.sz3)
                    m = z1 - z0
                    wts = np.array([1 if z in (0, Nz // 2) else 2 for z in range(z0, z1)], np.int64)
                    with _tick("p3 energy"):
                        E = _energy(s.hs, range(z0 - 2 * r, z1 + 2 * r), plan.padded, pool, "E0")
                    with parallel_section(), _tick("p3 opening+hist"):
                        K._opening_hist(E, r, tab, lo_l, 1.0 / step, _NBINS, wts, acc, cnt, _chunks(m))
                    del E
                    report(0.6 + 0.2 * (si + z1 / half) / len(specs), "marks")
                energy = acc.sum(axis=(0, 1))
                cum = np.cumsum(energy)
                ok = np.nonzero(cum <= budget)[0]
                s.thr = 0.0 if len(ok) == 0 else 2.0 ** (lo_l + ok[-1] * step)
                # at most this many samples can be marked: pass 4 marks L <= thr, which lie in the
                # float32 cells whose lowest value is <= thr
                s.mark_bound = int(cnt.sum(axis=0)[_CELL_LOWEST <= s.thr].sum())
        t_pass["pass3"] = time.perf_counter() - t_start - sum(t_pass.values())
        pool.bufs.clear()
        # ------------------------------------------------------------ storage
        rms_h = filters.rms_response(plan.padded, flt)
        preds = []
        for s in specs:
            if s.energy > 0 and s.h2 > 0:
                preds.append(_F16_C * 2.0**-11 * math.sqrt(s.h2 / N3) * rms_h / math.sqrt(s.energy))
        pred_db = 20.0 * math.log10(max(preds)) if preds else -math.inf
        storage = dtype
        if dtype == "auto":
            storage = "float16" if pred_db <= bound - _F16_MARGIN_DB else "float32"
        if storage != plan.storage:
            plan = _Plan(src.shape, quality, shading, storage, adaptive, plan.slab_bytes, out_path, src.dtype.itemsize)
            _check_room(plan, out_path)
        arrays = {s.name: (np.uint16 if storage == "float16" else np.uint32, plan.spec_len) for s in specs}
        # ------------------------------------------------------------ pass 4: encode
        report(0.8, "encode")
        sink = SpectrumSink(arrays, out_path)
        scales = []
        for s in specs:
            if storage == "float16":
                gn = gnorm if s.name == "grad" else 1.0
                scales.append(2.0 ** math.floor(math.log2(_F16_TARGET / s.hmax)) if s.hmax > 0 else 1.0 / (norm * gn))
            else:  # physical units where they are safe (then bit-identical to no normalisation)
                scales.append(1.0 / (norm * (gnorm if s.name == "grad" else 1.0)) if k_exp == 0 else 1.0)
        sd = specs[0]
        thr_s = sd.thr * scales[0] ** 2
        thr_stored = thr_s * _GUARD * _GUARD
        marked = 0
        halo = plan.halo
        live = [s for s in specs if not s.ones]  # a zero spectrum marks everything (as before)
        # marks that render would not use (at most MIN_MARKED_FRACTION of the samples, by pass 3's
        # bound) are not computed: the spectrum is then encoded as without adaptive filtering
        # (with shading a sample is marked where both spectra are weak: the smaller bound holds)
        bounds = [s.mark_bound for s in live]
        mark_bound = min(bounds) if live and None not in bounds else None
        marks = adaptive and not (
            _marks != "always" and mark_bound is not None and mark_bound <= filters.MIN_MARKED_FRACTION * N3
        )
        for z0 in range(0, Nz, plan.sz3):
            z1 = min(Nz, z0 + plan.sz3)
            m = z1 - z0
            planes = range(z0, z1)
            mk = None
            E0 = None
            if marks:
                mk = pool.get("mk", (m, Ny, Nx), np.uint8)
                if not live:
                    mk[:] = 1
                    cnt = m * Ny * Nx
                else:
                    with _tick("p4 energy"):
                        Es = [
                            _energy(s.hs, range(z0 - r, z1 + r), plan.padded, pool, f"E{q}") for q, s in enumerate(live)
                        ]
                    if sd in live:
                        E0 = Es[0]
                    with parallel_section(), _tick("p4 marks"):
                        cnt = int(
                            K._dilate_marks(
                                Es[0], r, live[0].thr, Es[-1], live[-1].thr, len(Es) > 1, mk, _chunks(m)
                            ).sum()
                        )
                    del Es
                marked += cnt
                if E0 is None:
                    E0 = _energy(sd.hs, range(z0 - r, z1 + r), plan.padded, pool, "E0")
            for si, s in enumerate(specs):
                Hs = s.hs.view(z0, z1)
                if Hs is None:
                    Hs = s.hs.read_planes(planes, pool.get("H", (m, Ny, Nx), np.float32))
                direct = sink.slot(s.name, m * Ny * plan.stride)
                rows = (
                    direct.reshape(m, Ny, plan.stride)
                    if direct is not None
                    else pool.get("rows", (m, Ny, plan.stride), arrays[s.name][0])
                )
                with parallel_section(), _tick("p4 encode"):
                    if storage == "float16":
                        if si == 0 and marks:
                            K._encode16_rows(Hs, scales[si], E0, r, mk, True, thr_s, thr_stored, halo, rows)
                        else:
                            K._encode16_rows(Hs, scales[si], Hs, 0, _NOMARKS, False, 0.0, 0.0, halo, rows)
                    else:
                        mode = (1 if marks else 2) if si == 0 else 0
                        K._encode32_rows(Hs, scales[si], mk if mk is not None else _NOMARKS, mode, halo, rows)
                if direct is None:
                    sink.write(s.name, rows)
                del Hs, rows, direct
            del mk, E0
            report(0.8 + 0.2 * z1 / Nz, "encode")
        pool = None
        for s in specs:
            sink.write(s.name, np.zeros(layout.LANES, arrays[s.name][0]))
            if s.hs is not None:
                s.hs.close()
        info = {"hd_max": hd, "threshold": math.ldexp(sd.thr, 2 * e), "small_weight": c_small}
        if shading:
            info["grad"] = {"threshold": math.ldexp(specs[1].thr, 2 * (e + eg))}
        info["marked_fraction"] = (marked / N3) if marks else 0.0
        if adaptive:
            bound_f = None if mark_bound is None else mark_bound / N3
            info["marks"] = {"computed": bool(marks), "at_most": bound_f}
        if units is not None:
            info.update(drr.spectrum_info(units, bone))
        info["threshold_stored"] = thr_stored
        info["storage"] = {
            "requested": dtype,
            "stored": storage,
            "bound_db": bound,
            "float16_predicted_db": round(pred_db, 2) if preds else None,
        }
        info["filter_choice"] = filter_choice
        if k_exp:
            info["exponent"] = int(k_exp)
        t_pass["pass4"] = time.perf_counter() - t_start - sum(t_pass.values())
        info["prepare"] = {
            "seconds": round(time.perf_counter() - t_start, 3),
            "temp_on_disk": bool(plan.temp_on_disk),
            "slab_bytes": plan.slab_bytes,
            "pass_seconds": {k: round(v, 3) for k, v in t_pass.items()},
        }
        if _TRACE is not None:
            info["prepare"]["trace"] = {k: round(v, 4) for k, v in _TRACE.items()}
        spec = Spectrum(
            shape=plan.shape,
            padded=plan.padded,
            filter=flt,
            quality=quality,
            storage=storage,
            data=None,
            scale=scales[0] * norm,
            grad=None,
            grad_scale=(scales[1] * norm * gnorm) if shading else 1.0,
            background=offset,
            adaptive_db=tol_db,
            spacing=sp,
            info=info,
        )
        arrs = sink.finish(spec._header())
        sink = None
        spec.data = arrs["data"]
        spec.grad = arrs.get("grad")
    except BaseException:
        if sink is not None:
            sink.abort()
        raise
    finally:
        for s in specs:
            for st in (s.t1, s.hs):
                if st is not None:
                    st.close()
    report(1.0, "done")
    return spec


_NOMARKS = np.zeros((1, 1, 1), np.uint8)
#: The lowest value of each float32 cell of kernels.prep._cell_count (inf for inf / NaN cells).
_CELL_LOWEST = K._cell_lowest()


class _Pool:
    """Slab buffers reused from slab to slab and from pass to pass (each pass names its buffers
    after shared slots): fresh pages cost a fault on first touch, slow on this kind of machine."""

    SLOTS = {
        "x": 1,
        "zb": 1,
        "E0": 1,
        "gm": 2,
        "yb": 2,
        "Ha": 2,
        "embed": 3,
        "pos": 3,
        "Hm": 3,
        "neg": 4,
        "E1": 4,
        "mk": 5,
        "H": 6,
        "rows": 7,
    }

    def __init__(self):
        self.bufs = {}

    def get(self, name, shape, dtype) -> np.ndarray:
        dt = np.dtype(dtype)
        key = self.SLOTS.get(name, name)
        n = int(np.prod(shape)) * dt.itemsize
        b = self.bufs.get(key)
        if b is None or b.size < n:
            self.bufs.pop(key, None)
            b = np.empty(max(n, 1), np.uint8)
            self.bufs[key] = b
        return b[:n].view(dt).reshape(shape)


def _chunks(m: int) -> int:
    """Chunks of output planes for the fused rank-filter kernels (each recomputes 2r-4r planes)."""
    import numba

    return max(1, min(m, numba.get_num_threads()))


def _energy(hs: ColumnStore, planes, padded, pool: _Pool, name: str) -> np.ndarray:
    """The pair energies e = (H(k)^2 + H(-k)^2) / 2 of ``planes`` (indices modulo Nz), from H and
    its mirrored planes (2 cz - iz): read in place when the store is in RAM, else read back."""
    Nz, Ny, Nx = padded
    planes = [int(p) for p in planes]
    cz = Nz // 2
    mirror = [2 * cz - p for p in planes]
    E = pool.get(name, (len(planes), Ny, Nx), np.float32)
    if hs.arr is not None:
        ia = np.array([p % Nz for p in planes], np.int64)
        im = np.array([p % Nz for p in mirror], np.int64)
        Hs = Ms = hs.arr
    else:
        Hs = hs.read_planes(planes, pool.get("Ha", (len(planes), Ny, Nx), np.float32))
        Ms = hs.read_planes(mirror, pool.get("Hm", (len(planes), Ny, Nx), np.float32))
        ia = im = np.arange(len(planes), dtype=np.int64)
    with parallel_section():
        K._pair_energy_planes(Hs, ia, Ms, im, E)
    return E


def _default_tmp() -> str:
    import tempfile

    return tempfile.gettempdir()


def _check_room(plan: _Plan, out_path) -> None:
    """MemoryError / OSError before allocating when the run cannot fit."""
    avail = _available_bytes()
    if avail is not None and plan.peak_bytes > avail:
        hint = "" if out_path is not None else "; pass out=PATH to write the spectrum to a file instead"
        raise MemoryError(
            f"preparing a {plan.shape} volume needs about {plan.peak_bytes / 2**30:.1f} GiB of memory, "
            f"{avail / 2**30:.1f} GiB available{hint}"
        )
    if plan.temp_on_disk or out_path is not None:
        import shutil

        d = out_path.parent if out_path is not None else Path(_default_tmp())
        need = (plan.temp_bytes if plan.temp_on_disk else 0) + (plan.spec_bytes if out_path is not None else 0)
        free = shutil.disk_usage(d).free
        if need > free:
            raise MemoryError(
                f"preparing a {plan.shape} volume needs about {need / 2**30:.1f} GiB of disk in {str(d)!r}, "
                f"{free / 2**30:.1f} GiB free"
            )
