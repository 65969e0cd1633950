"""The passes of ``prepare`` (sections 2, 4 and 5 of the paper), streamed, over one state object.

The volume, its padded transform and the encoded spectrum are never held whole at float
precision: :func:`run` runs five passes over slabs (z-planes) or bands (x-frequencies), with the
intermediates in RAM when they are small and in unlinked temporary files otherwise (plain file
I/O into slab buffers, so their pages never count in the process's RSS).  One implementation
serves every size: a small volume is one slab and one band, and a grid whose padded volume and
half transform fit the slab budget (``_Plan.whole``) is transformed whole, by an rfftn into one
complex buffer that every spectrum reuses (the transforms of zero lines pruned as the bands
prune them: :func:`_rfftn_into`), with the Hartley spectrum written over the padded volume (no
T1, no band copies).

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
      dilation -> a bound on the number of marks (not run
      where a small grid's window sums already bound the
      marks below filters.MIN_MARKED_FRACTION)
4     per output z-slab (+r halo): marks (only where the bound the spectrum: 2 (4) bytes per padded
      exceeds filters.MIN_MARKED_FRACTION: render ignores      voxel and row (x2 shading), in RAM or
      fewer), float16 (or float32) encoding with the mark      written to the spectrum file
      bits, x-rows with the halo
====  =======================================================  =====================================

In code: :func:`_scan_pass` (0), :func:`_scaling` (normalisation), :func:`_transform_pass`
(1), :func:`_band_pass` (2), :func:`_threshold_pass` (3), :func:`_choose_encoding`,
:func:`_encode_pass` (4) and :func:`_assemble` (``info`` and the :class:`Spectrum`), each over
one :class:`_State`.  Each step's wall time is summed per call into
``spec.info["prepare"]["trace"]``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import threading
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.fft as sfft

from . import aliasing, drr, filters, layout
from . import channels as _channels
from ._jit import parallel_section
from .kernels import prep as K
from .prep_config import Config
from .prep_plan import _Plan, check_room, default_tmp
from .spectrum import HEADER_RESERVE, Encoding, Spectrum
from .streaming import BlockStore, ColumnStore, SpectrumSink, VolumeSource

#: float16 rounding error of an image, relative, predicted as C * 2^-11 * ||f/h|| * rms(h) / ||f||
#: (f/h the premultiplied volume, h the large filter's response).  On the worst of 73 views
#: (testing.worst_views.poses) of 34 volumes (content at faces, edges and corners, odd / even /
#: non-cubic, CT and the real volumes block-averaged) the rounding measured 0.22-0.60 times the
#: bare expression at balanced and high, up to 0.75 at fast (python -m bench.worst_views).
_F16_C = 0.8
#: prepare keeps every prediction of a spectrum's worst-view error (aliasing, periodised tails,
#: float16 rounding, summed as energies) this far below the preset's bound.
_MARGIN_DB = 1.0
#: Where float32 does not keep the bound either (tails wider than the cap would be needed), it is
#: stored only if it lowers the prediction this much (it doubles the spectrum's bytes).
_F32_GAIN_DB = 1.0
#: The FFT tails prepare may choose (fractions of the image, see aliasing.tail_db): the preset's
#: own, else the smallest of these whose prediction keeps the bound, else the largest.  4 and 8
#: for content cut by the faces at ``high``: its worst views at tail 2 measured -58 to -61 dB on
#: the small boxes of bench.worst_views, at 4 -59.9 to -68, at 8 -65 to -75 (a grid of about 5 and
#: 9 times the image per axis; bench/RESULTS.md "the worst view against the period's phase envelope").
_TAILS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
#: Largest magnitude stored in float16 after scaling (binary16 max is 65504).
_F16_TARGET = 2.0**14
_NBINS = 4096
_WORKERS = max(1, min(4, os.cpu_count() or 1))
#: The guard band of the marks (relative energy): pass 4 marks samples with e <= thr and clears
#: the mark bit of those with thr < e <= thr * _GUARD^2; render takes the small filter where the
#: bits are set and the decoded pair energy is <= thr * _GUARD (``encoding.threshold_stored``),
#: the middle of the band, so float16's rounding (< 2^-9 in energy) cannot move a sample across
#: it: an unmarked sample just above the band, whose low bits are its value's, is never taken.
#: (Spectra from before kept thr * _GUARD^2, the band's top: there, unmarked samples within
#: rounding of it could be taken with the small filter -- 10 dB more error on some views.)
_GUARD = 1.01
_FLT_MAX = float(np.finfo(np.float32).max)
_NOMARKS = np.zeros((1, 1, 1), np.uint8)
#: The lowest value of each float32 cell of kernels.prep._cell_count (inf for inf / NaN cells).
_CELL_LOWEST = K._cell_lowest()


class _Spec1:
    """What the passes gather for one spectrum (the volume's, or |grad f|'s)."""

    def __init__(self, name, chan=None):
        self.name = name
        self.chan = chan  # a stored channel's index (fvr_numba.channels), None for data / grad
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
        self.proj = None  # a stored channel's axis projections (pass 1: its views' FFT tails)


@dataclass(eq=False)
class _State:
    """One preparation in progress: its config, plan, and what each pass leaves for the next."""

    cfg: Config
    src: VolumeSource
    plan: _Plan
    background: object  # None | "edge" | float, after the CT-number map (units="hu")
    t_start: float
    trace: dict = field(default_factory=dict)  # step name -> seconds (this call only)
    t_pass: dict = field(default_factory=dict)
    pool: _Pool = field(default_factory=lambda: _Pool())
    specs: list = field(default_factory=list)
    sink: SpectrumSink | None = None
    sink_block: np.ndarray | None = None  # the in-RAM spectrum's bytes, the whole grid's rfftn buffer first
    chv: _channels.ChannelVolume | None = None  # the channels' view of the volume, or None
    # pass 0
    lo: float = 0.0
    hi: float = 0.0
    offset: float = 0.0
    alias_db: float | None = None
    prof: aliasing.AxisProfiles | None = None
    filter_choice: dict = field(default_factory=dict)
    # scaling
    norm: float = 1.0
    e: int = 0
    b_sub: float = 0.0
    off_n: float = 0.0
    gnorm: float = 1.0
    eg: int = 0
    k_exp: int = 0
    # pass 1 and after
    pm: tuple = ()  # premultipliers per axis
    rs: tuple = ()  # the small filter's ratio r = sinc / h per axis
    sums: np.ndarray | None = None
    c_small: float = 1.0
    hd: float = 0.0
    # storage and pass 4
    storage: str = "float16"
    energies: list | None = None  # per axis, the energy of each plane of (f - b) (the profiles)
    proj: aliasing.Projections | None = None  # the three axis projections of (f - b) norm
    tail: float = 0.0
    chan_tails: dict | None = None  # the channel views' tails (channels.pack_tails), channel spectra only
    zoom_tails: tuple = ()  # the zoomed views' tails (aliasing.zoom_table), none for a fixed tail
    accuracy: dict = field(default_factory=dict)
    pred_db: float = -math.inf
    bare_db: float = -math.inf
    has_pred: bool = False
    scales: list = field(default_factory=list)
    thr_s: float = 0.0
    thr_stored: float = 0.0
    thr_guard: float = 0.0
    marks: bool = False
    mark_bound: int | None = None
    marked: int = 0

    @property
    def adaptive(self) -> bool:
        return self.cfg.adaptive_db is not None

    @property
    def n3(self) -> float:
        Nz, Ny, Nx = self.plan.padded
        return float(Nz * Ny * Nx)

    @contextlib.contextmanager
    def tick(self, name: str):
        """Add the block's wall time to this call's trace under ``name``."""
        t = time.perf_counter()
        try:
            yield
        finally:
            self.trace[name] = self.trace.get(name, 0.0) + time.perf_counter() - t

    def lap(self, name: str) -> None:
        """The time since the previous lap (the start) as pass ``name``."""
        self.t_pass[name] = time.perf_counter() - self.t_start - sum(self.t_pass.values())

    def report(self, frac: float, stage: str) -> None:
        if self.cfg.progress is not None:
            self.cfg.progress(min(1.0, max(0.0, frac)), 1.0, stage)


# ----------------------------------------------------------------------------- entry point
def run(volume, cfg: Config) -> Spectrum:
    """Prepare ``volume`` as ``cfg`` says (the internal entry point of ``prepare``).

    Parameters
    ----------
    volume : array-like (z, y, x)
        As :func:`fvr_numba.preparation.prepare`.
    cfg : Config
        From :func:`fvr_numba.prep_config.configure`.

    Returns
    -------
    Spectrum

    Raises
    ------
    TypeError, ValueError, MemoryError
        As :func:`fvr_numba.preparation.prepare`.
    """
    if not isinstance(cfg, Config):
        raise TypeError(f"cfg must be a Config (preparation.configure), got {type(cfg).__name__}")
    with _no_hugepages():
        return _run(volume, cfg)


def _run(volume, cfg: Config) -> Spectrum:
    t_start = time.perf_counter()
    bg = cfg.background
    chv = None
    if cfg.channels is not None:  # D and the channels of each slab, from one read (fvr_numba.channels)
        volume = chv = _channels.bind(cfg.channels, volume, lambda c: _channel_bytes(cfg, volume, c))
    elif cfg.units is not None or cfg.bone is not None:  # CT numbers -> HU + 1000, read lazily (fvr_numba.drr)
        volume, bg = drr.prepare_volume(volume, cfg.units, cfg.bone, bg)
    src = VolumeSource(volume)
    plan = _Plan(
        src.shape,
        cfg.filter,
        cfg.shading,
        "float32" if cfg.storage == "float32" else "float16",
        cfg.adaptive_db is not None,
        cfg.budgets,
        cfg.path is not None,
        src.dtype.itemsize,
        extra=0 if chv is None else len(chv.stored),
    )
    check_room(plan, cfg.path)
    st = _State(cfg=cfg, src=src, plan=plan, background=bg, t_start=t_start, chv=chv)
    st.report(0.0, "transform")
    _scan_pass(st)
    _scaling(st)
    try:
        _transform_setup(st)
        _transform_pass(st)
        _band_pass(st)
        _threshold_pass(st)
        _choose_encoding(st)
        _encode_pass(st)
        spec = _assemble(st)
    except BaseException:
        if st.sink is not None:
            st.sink.abort()
        raise
    finally:
        for s in st.specs:
            for store in (s.t1, s.hs):
                if store is not None:
                    store.close()
    st.report(1.0, "done")
    _warn_accuracy(st)
    return spec


def _warn_accuracy(st: _State) -> None:
    """An :class:`fvr_numba.filters.AccuracyWarning` where the predicted worst view misses the bound."""
    acc, cfg = st.accuracy, st.cfg
    if acc.get("bound_kept", True) and acc.get("zoomed_bound_kept", True):
        return
    zoomed = [z for z in acc.get("zoomed") or () if not z["kept"]]
    at = [f"{acc['predicted_db']} dB"] if not acc.get("bound_kept", True) else []
    if zoomed:  # even the largest tail a zoomed view may take
        worst = max(z["predicted_db"] for z in zoomed)
        at.append(f"{worst} dB on views zoomed below the voxel (pixel_size < the smallest spacing)")
    at = " and ".join(at)
    warnings.warn(
        f"quality={cfg.quality!r}: the predicted worst-view error (an upper estimate) {at} misses the preset's "
        f"{cfg.bound_db:g} dB bound (the FFT tail's periodised band-limited ringing "
        f"{acc['tail_predicted_db']} dB, aliasing {acc['aliasing_predicted_db']} dB: content cut by the volume's "
        "faces rings beyond its footprint); spec.info['storage'] records it",
        filters.AccuracyWarning,
        stacklevel=5,  # prepare's caller (prepare -> run -> _run -> here)
    )


def _channel_bytes(cfg: Config, volume, c: int) -> int:
    """The peak bytes of preparing ``c`` channels of ``volume`` (for the refusal of too many)."""
    shape = tuple(int(n) for n in np.shape(volume)) if not hasattr(volume, "shape") else tuple(volume.shape)
    store = "float32" if cfg.storage == "float32" else "float16"
    args = (cfg.filter, cfg.shading, store, cfg.adaptive_db is not None, cfg.budgets, cfg.path is not None, 4)
    return _Plan(shape, *args, extra=c - 1).peak_bytes


# ----------------------------------------------------------------------------- pass 0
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


def _scan_pass(st: _State) -> None:
    """Pass 0: range, background and (where the filter may still change) the aliasing
    prediction, which picks the filter."""
    cfg, src, bg = st.cfg, st.src, st.background
    edge = isinstance(bg, str) and bg == "edge"
    need_scan = src.is_float or edge
    # the aliasing predictor's profiles: in pass 0 where a stronger filter may be chosen (it must
    # be fixed before pass 1's premultiplier) or where pass 0 runs anyway, else in pass 1
    up = cfg.upgrade
    prof = None
    if need_scan or up is not None:
        prof = aliasing.AxisProfiles(st.plan.shape, None if edge else (0.0 if bg is None else bg))
        sc = _scan(src, edge, st.plan.sz1, prof)
    if need_scan:
        st.lo, st.hi = sc.lo, sc.hi
        st.offset = float(np.median(sc.faces)) if edge else (0.0 if bg is None else bg)
    else:
        st.lo, st.hi = _dtype_range(src.dtype)
        st.offset = 0.0 if bg is None else bg
    if prof is not None:
        st.energies = prof.energies(st.offset)
        st.alias_db = aliasing.predict_db(st.energies, st.plan.shape, st.plan.padded, cfg.filter)
        if up is not None and st.alias_db > cfg.bound_db - aliasing.MARGIN_DB:
            st.plan = st.plan.replace(flt=up)
            check_room(st.plan, cfg.path)
    st.filter_choice = {"predicted_db": None, "bound_db": cfg.bound_db, "preset_filter": cfg.filter.name}


def _scaling(st: _State) -> None:
    """The normalisation by powers of two (exact) and the refusals of volumes whose line
    integrals float32 cannot represent."""
    sp = st.cfg.spacing
    M = max(st.hi - st.offset, st.offset - st.lo, 0.0)  # max |f - b| (a bound for integer input)
    if M * min(sp) > _FLT_MAX:
        # a ray through the largest voxel along its shortest side already integrates beyond float32
        raise ValueError(
            f"volume values up to |f - b| = {M:.3g} give line integrals of at least {M * min(sp):.3g} (value x "
            f"length), beyond float32's range (3.4e38) in which images are computed; scale the volume down"
        )
    diag = math.sqrt(sum((n * s) ** 2 for n, s in zip(st.plan.shape, sp)))
    if 0 < M and M * diag < 2.0**-149:
        raise ValueError(
            f"volume values up to |f - b| = {M:.3g} give line integrals below {M * diag:.3g}, under float32's "
            f"smallest value (1.4e-45) in which images are computed (every pixel would be 0); scale the volume up"
        )
    st.e = math.frexp(M)[1] if M > 0 else 0
    st.norm = math.ldexp(1.0, -st.e)  # g = (f - b) * norm has max |g| in [0.5, 1)
    # f - b: after the float32 conversion (as before, exact for the dtypes float32 holds), or
    # before it for those it does not (64-bit floats, 32/64-bit integers), so that a large b
    # cannot swallow the variation
    dt = st.src.dtype
    pre = (dt.kind == "f" and dt.itemsize > 4) or (dt.kind in "iu" and dt.itemsize >= 4)
    st.b_sub = st.offset if pre else 0.0
    st.off_n = (st.offset - st.b_sub) * st.norm
    # |grad g| <= 2 sqrt(3) / min(spacing): normalised too where the spacing would overflow it
    gb = 2.0 * math.sqrt(3.0) / min(sp)
    st.eg = 0 if 2.0**-60 < gb < 2.0**60 else math.frexp(gb)[1]
    st.gnorm = math.ldexp(1.0, -st.eg)
    # render computes in units of 2^k when the physical values are far from 1 (rendering._execute)
    F = float(np.prod(sp)) / min(sp) ** 2
    st.k_exp = 0 if (M == 0 or 2.0**-40 <= M * F <= 2.0**40) else math.frexp(M * F)[1]


# ----------------------------------------------------------------------------- pass 1
def _transform_setup(st: _State) -> None:
    """Premultipliers, the small filter's ratios, and the per-spectrum T1 stores (or whole
    padded volumes)."""
    plan, flt = st.plan, st.plan.flt
    nz, ny, nx = plan.shape
    Nz, Ny, Nx = plan.padded
    st.prof = aliasing.AxisProfiles(plan.shape, st.off_n) if st.alias_db is None else None  # else pass 1 adds
    st.proj = aliasing.Projections(plan.shape, st.off_n)
    st.pm = tuple(filters.premultiplier(n, N, flt) for n, N in zip(plan.shape, plan.padded))
    st.rs = tuple(
        np.sinc((np.arange(n, dtype=np.float64) - n // 2) / N) / filters.phi_hat((np.arange(n) - n // 2) / N, flt)
        for n, N in zip(plan.shape, plan.padded)
    )
    st.specs = [_Spec1("data")] + ([_Spec1("grad")] if st.cfg.shading else [])
    if st.chv is not None:
        st.specs += [_Spec1(f"ch{c}", chan=c) for c in st.chv.stored]
        for s in st.specs:
            if s.chan is not None:
                s.proj = aliasing.Projections(plan.shape, 0.0, np.float32)
    t1dir = _tmpdir(st) if plan.t1_on_disk else None
    for s in st.specs:
        if plan.whole:
            s.padded = np.empty(plan.padded, np.float32)
        else:
            s.t1 = BlockStore(nz, ny, [w for _, w in plan.bands], np.complex64, t1dir)


def _tmpdir(st: _State) -> str | None:
    if not st.plan.temp_on_disk:
        return None
    return str(st.cfg.path.parent) if st.cfg.path is not None else default_tmp()


def _transform_pass(st: _State) -> None:
    """Pass 1: per z-slab, normalise, |grad f| and the energy sums, premultiply, rfft over x
    (or embed into the whole padded volume); then the energies, the aliasing prediction (where
    pass 0 did not make it), the small filter's weight and eq. 16's h_d-max."""
    plan = st.plan
    nz = plan.shape[0]
    Nz = plan.padded[0]
    st.sums = np.zeros((nz, 4))
    for z0 in range(0, nz, plan.sz1):
        z1 = min(nz, z0 + plan.sz1)
        _transform_slab(st, z0, z1)
        st.report(0.3 * z1 / nz, "transform")
    if plan.whole:  # the padding planes
        for s in st.specs:
            s.padded[nz - nz // 2 : Nz - nz // 2] = 0.0
    st.lap("pass0_1")
    flt = plan.flt
    if st.prof is not None:
        st.energies = st.prof.energies(st.off_n)
        st.alias_db = aliasing.predict_db(st.energies, plan.shape, plan.padded, flt)
    st.filter_choice.update(
        predicted_db=round(st.alias_db, 2) if math.isfinite(st.alias_db) else None,
        filter=flt.name,
        upgraded=flt != st.cfg.filter,
    )
    st.pool.bufs.clear()  # (each pass's buffers go: retained, they added ~0.7 GB at 600 x 512 x 512)
    sums = st.sums
    st.specs[0].energy = float(sums[:, 0].sum())
    if st.cfg.shading:
        st.specs[1].energy = float(sums[:, 1].sum())
    st.c_small = 1.0
    if st.adaptive:
        s1, s2 = float(sums[:, 2].sum()), float(sums[:, 3].sum())
        st.c_small = s1 / s2 if s2 > 0 else 1.0
    st.hd = filters.hd_max_3d(plan.shape, plan.padded, flt, st.c_small)


def _transform_slab(st: _State, z0: int, z1: int) -> None:
    plan, pool, sp = st.plan, st.pool, st.cfg.spacing
    nz, ny, nx = plan.shape
    Nx = plan.padded[2]
    shading = st.cfg.shading
    need_g = shading or st.adaptive
    pz, py, px = st.pm
    rz, ry, rx = st.rs
    r0, r1 = (max(0, z0 - 1), min(nz, z1 + 1)) if need_g else (z0, z1)
    chans = ()
    with st.tick("p1 read"):
        if st.chv is None:
            a = st.src.read(r0, r1)
        else:  # D and the stored channels from one read; the channels normalised as D
            a, ch = st.chv.read_all(r0, r1)
            ch *= np.float32(st.norm)
            chans = [(s, ch[i], 0.0, z0 - r0) for i, s in enumerate(x for x in st.specs if x.chan is not None)]
            for s, v, _, ll in chans:
                part = v[ll : ll + (z1 - z0)].ravel()
                s.energy += float(np.dot(part, part))
    x = pool.get("x", a.shape, np.float32)
    with parallel_section(), st.tick("p1 to_f32"):
        K._to_f32(a, st.b_sub, st.norm, x, math.prod(plan.shape))
    del a
    st.src.release(r0, r1)
    l0 = z0 - r0
    m = z1 - z0
    # |grad f| is stored only for the gradient spectrum (adaptive needs only its sums)
    gm = pool.get("gm", (m, ny, nx), np.float32) if shading else np.empty((1, 1, 1), np.float32)
    if st.prof is not None:  # the predictor's profiles of (f - b) norm (x - off_n)
        with st.tick("p1 prof"):
            st.prof.add(x, z0, l0, m)
    with st.tick("p1 projections"):
        st.proj.add(x, z0, l0, m)
        for s, v, _, ll in chans:  # the stored channels' own (their views' tails, _channel_tails)
            s.proj.add(v, z0, ll, m)
    with parallel_section(), st.tick("p1 stats"):
        K._slab_stats(
            x, l0, r0, nz, float(sp[0]), float(sp[1]), float(sp[2]), st.gnorm, st.off_n,
            rz[z0:z1], ry, rx, need_g, shading, gm, st.sums[z0:z1],
        )  # fmt: skip
    specs = st.specs
    for s, vol, off, ll in (
        ((specs[0], x, st.off_n, l0),) + (((specs[1], gm, 0.0, 0),) if shading else ()) + tuple(chans)
    ):
        if plan.whole:
            with parallel_section(), st.tick("p1 embed"):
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


# ----------------------------------------------------------------------------- pass 2
def _wants_e(st: _State, s: _Spec1) -> bool:
    """Whether pass 2 takes max e of spectrum ``s``: pass 3's thresholds and the marks use it,
    for the data and gradient spectra only (the stored channels carry no marks: their max e
    stays 0, unused)."""
    return st.adaptive and s.chan is None


def _band_columns(plan: _Plan) -> tuple[list, list]:
    """Per band: (positive columns' start, width, negative columns' start, width) of H; and
    the column blocks of the H store in write order."""
    Nx = plan.padded[2]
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
    return cols, col_list


def _band_pass(st: _State) -> None:
    """Pass 2: the FFTs over z and y band by band (or one rfftn of the whole padded volume),
    the Hartley repack into H, and max |H|, max e, sum H^2."""
    cols, col_list = _band_columns(st.plan)
    t2dir = _tmpdir(st) if st.plan.t2_on_disk else None
    n = len(st.specs)
    G = _rfftn_buffer(st) if st.plan.whole else None  # every spectrum's rfftn
    for si, s in enumerate(st.specs):
        stage = "transform" if si == 0 else ("gradient" if s.chan is None else "channels")
        st.report(0.3 + 0.3 * si / n, stage)
        if st.plan.whole:
            _band_whole(st, s, cols, col_list, G)
            st.report(0.3 + 0.3 * (si + 1) / n, stage)
            continue
        s.hs = ColumnStore(st.plan.padded, col_list, np.float32, t2dir)
        ci = 0
        for j in range(len(st.plan.bands)):
            ci = _band(st, s, j, cols[j], ci)
            st.report(0.3 + 0.3 * (si + (j + 1) / len(st.plan.bands)) / n, stage)
        s.t1.close()
        s.t1 = None
    st.lap("pass2")
    st.pool.bufs.clear()


def _sink_arrays(st: _State, storage: str) -> dict:
    """The spectrum's arrays (name -> (dtype, length)) stored as ``storage``."""
    code = np.uint16 if storage == "float16" else np.uint32
    return {s.name: (code, st.plan.spec_len) for s in st.specs}


def _rfftn_buffer(st: _State) -> np.ndarray:
    """The whole grid's rfftn buffer (complex64, (Nz, Ny, Nx // 2 + 1)): the head of the block
    that will hold the in-RAM spectrum's arrays (``st.sink_block``, in the planned storage) where
    that block is as large (two spectra or more in float16: channels, shading), so that pass 4
    writes the spectrum into pages the FFTs touched already instead of fresh ones (~130 MB of
    page faults fewer at 256^3, ~3 us each on this machine); else a buffer of its own."""
    plan = st.plan
    Nz, Ny, _ = plan.padded
    shape = (Nz, Ny, plan.Nh)
    nbytes = Nz * Ny * plan.Nh * 8
    if st.cfg.path is None:
        size = SpectrumSink.offsets(_sink_arrays(st, plan.storage))[-1]
        if size >= nbytes:
            st.sink_block = np.empty(size, np.uint8)
            return st.sink_block[:nbytes].view(np.complex64).reshape(shape)
    return np.empty(shape, np.complex64)


#: The x-rfft of a whole grid is taken by runs of planes of about this many bytes of output.
_RFFT_RUN_BYTES = 8 << 20


def _rfftn_into(a: np.ndarray, shape, out: np.ndarray) -> np.ndarray:
    """``scipy.fft.rfftn(a)`` computed in ``out`` (complex64, (Nz, Ny, Nx // 2 + 1)) for ``a``
    the padded grid of a volume of ``shape`` placed with voxel n // 2 at index 0 (zero but on
    the runs [0, n - n // 2) and [N - n // 2, N) of z and y): the rfft over x of the volume's
    rows only, then the FFT over z of its rows only, then the FFT over y, the last two in place.
    That is pocketfft's own rfftn (r2c over the last axis, then c2c over the others in order,
    each line by the same plan) without the transforms of lines that are zero (their transform
    is zero; the band pass, :func:`_band`, prunes them the same way): the same bits, a third
    less work, and one buffer for all spectra instead of a fresh one each (its first touch:
    ~130 MB of page faults per spectrum at 256^3)."""
    Nz, Ny, _ = a.shape
    nz, ny = int(shape[0]), int(shape[1])
    cz, cy = nz // 2, ny // 2
    zr = [(0, nz - cz), (Nz - cz, Nz)]
    yr = [(0, ny - cy), (Ny - cy, Ny)]
    out[nz - cz : Nz - cz] = 0
    out[:, ny - cy : Ny - cy] = 0
    step = max(1, _RFFT_RUN_BYTES // (ny * out.shape[2] * 8))
    for z0, z1 in zr:
        for q in range(z0, z1, step):
            q1 = min(z1, q + step)
            for y0, y1 in yr:
                out[q:q1, y0:y1] = sfft.rfft(a[q:q1, y0:y1], axis=-1, workers=_WORKERS)
    for y0, y1 in yr:
        v = out[:, y0:y1]
        r = sfft.fft(v, axis=0, overwrite_x=True, workers=_WORKERS)  # in place (complex input)
        if r is not v and not np.shares_memory(r, v):  # pragma: no cover - scipy always does
            v[...] = r
    return sfft.fft(out, axis=1, overwrite_x=True, workers=_WORKERS)


def _band_whole(st: _State, s: _Spec1, cols, col_list, buf: np.ndarray) -> None:
    Nz, Ny, Nx = st.plan.padded
    with st.tick("p2 rfftn"):
        G = _rfftn_into(s.padded, st.plan.shape, buf)
    s.hs = ColumnStore(st.plan.padded, col_list, np.float32, arr=s.padded)  # H over the volume
    s.padded = None
    ixp, wp, ixn, wn = cols[0]
    ext = np.zeros((Nz, 3))
    with parallel_section(), st.tick("p2 hartley"):
        K._hartley_band(
            G, 0, Nx, Nx // 2, s.hs.arr[:, :, ixp : ixp + wp], ixn, s.hs.arr[:, :, ixn : ixn + wn], _wants_e(st, s), ext
        )
    del G
    s.hmax = float(ext[:, 0].max())
    s.h2 = float(ext[:, 2].sum())
    s.emax = float(ext[:, 1].max())


def _band(st: _State, s: _Spec1, j: int, col, ci: int) -> int:
    """Band j of spectrum ``s``: pad z, FFT z, pad y, FFT y, Hartley into H's columns; returns
    the next column block to write."""
    plan, pool = st.plan, st.pool
    nz, ny, _ = plan.shape
    Nz, Ny, Nx = plan.padded
    a_, w_ = plan.bands[j]
    cy, cz = ny // 2, nz // 2
    with st.tick("p2 zpad"):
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
    with st.tick("p2 fft z"):
        zb = sfft.fft(zb, axis=0, overwrite_x=True, workers=_WORKERS)
    with st.tick("p2 ypad"):
        yb = pool.get("yb", (Nz, Ny, w_), np.complex64)
        yb[:, ny - cy : Ny - cy] = 0
        yb[:, Ny - cy :] = zb[:, :cy]
        yb[:, : ny - cy] = zb[:, cy:]
        del zb
    with st.tick("p2 fft y"):
        G = sfft.fft(yb, axis=1, overwrite_x=True, workers=_WORKERS)
        del yb
    ixp, wp, ixn, wn = col
    if s.hs.arr is not None:  # in RAM: straight into the store's columns
        pos, neg = s.hs.arr[:, :, ixp : ixp + wp], s.hs.arr[:, :, ixn : ixn + wn]
    else:
        pos = pool.get("pos", (Nz, Ny, wp), np.float32)
        neg = pool.get("neg", (Nz, Ny, wn), np.float32)
    ext = np.zeros((Nz, 3))
    with parallel_section(), st.tick("p2 hartley"):
        K._hartley_band(G, a_, Nx, Nx // 2, pos, ixn, neg, _wants_e(st, s), ext)
    del G
    s.hmax = max(s.hmax, float(ext[:, 0].max()))
    s.h2 += float(ext[:, 2].sum())
    s.emax = max(s.emax, float(ext[:, 1].max()))
    with st.tick("p2 store"):
        for arr_h, w in ((pos, wp), (neg, wn)):
            if w:
                if s.hs.arr is None:
                    s.hs.write(ci, arr_h)
                ci += 1
    return ci


# ----------------------------------------------------------------------------- pass 3
def _threshold_pass(st: _State) -> None:
    """Pass 3 (adaptive only): each spectrum's threshold of eq. 16 and a bound on its marks."""
    if st.adaptive:
        st.report(0.6, "marks")
        # pass 4 computes no marks whatever the rest of this pass would find: not run
        specs = [] if _marks_ruled_out(st) else st.specs
        for si, s in enumerate(specs):
            # the stored channels carry no marks (render takes the large filter for them): on the
            # CThead in HU (256^3) their own thresholds would allow at most 0.0008 % and 0.0004 %
            # of the air and bone spectra to be marked at balanced, 7 % and 12 % at fast, against
            # MIN_MARKED_FRACTION = 2 %, for this pass's cost per channel (about an eighth of a
            # one-channel prepare)
            if s.chan is None:
                _threshold(st, s, si)
    st.lap("pass3")
    st.pool.bufs.clear()


def _budget(st: _State, s: _Spec1) -> float:
    """The small filter's error budget of eq. 16 (energy, in the units of the pair energies)."""
    return (10.0 ** (st.cfg.adaptive_db / 20.0)) ** 2 * s.energy * st.n3 / max(st.hd, 1e-12) ** 2


#: Grids of at most this many samples (kept in RAM) are first checked by :func:`_window_bound`
#: (numpy, ~60 bytes per sample at its peak), whose bound may rule the marks out before pass 3's
#: kernels are compiled or run (the demo: 1.7 % at most at ``balanced``).
_WINDOW_CHECK_MAX = 1 << 21


def _marks_ruled_out(st: _State) -> bool:
    """True when pass 4 would compute no marks whatever pass 3 found: some spectrum's
    :func:`_window_bound` is at most ``filters.MIN_MARKED_FRACTION`` of the grid (pass 3's own
    bound, never larger, would then be too, and ``_encode_setup`` takes the smallest).  The
    spectra then keep threshold 0 (unused: no marks, render takes the large filter everywhere)
    and that bound as ``mark_bound`` (the others the trivial one, every sample)."""
    if st.cfg.marks == "always" or st.n3 > _WINDOW_CHECK_MAX:
        return False
    live = [s for s in st.specs if s.chan is None and s.emax > 0.0]
    for s in live:
        bound = _window_bound(st, s)
        if bound is not None and bound <= filters.MIN_MARKED_FRACTION * st.n3:
            for t in st.specs:
                if t.chan is None:
                    t.thr, t.ones = 0.0, t.emax <= 0.0
                    t.mark_bound = bound if t is s else int(st.n3)
            return True
    return False


def _box_sums(e: np.ndarray, r: int) -> np.ndarray:
    """Periodic sums of ``e`` over the (2r+1)^3 windows centred on every sample (float64; shifted
    copies added, axis by axis: no cancellation)."""
    for ax in range(3):
        out = e.copy()
        for d in range(1, r + 1):
            out += np.roll(e, d, axis=ax)
            out += np.roll(e, -d, axis=ax)
        e = out
    return e


def _window_bound(st: _State, s: _Spec1) -> int | None:
    """An upper bound on pass 3's ``mark_bound`` of ``s`` from the pair energies alone (None for
    a spectrum not in RAM, or windows wider than the grid).

    Pass 3 bounds the marks by the samples whose dilation L (max of e over the (2r+1)^3 window)
    has its float32 cell's lowest value <= thr, where the energy of the samples whose closing
    L2 <= thr (thr's histogram bin: wider than a cell) is within the budget.  Each such sample k
    has L2 <= L(k) on its whole window (which holds k), so the window's energy, and the samples'
    own energies together, are within the budget: the bound is the largest number of samples
    whose window sums are within it and whose energies, the smallest first, sum within it (where
    that is at most ``filters.MIN_MARKED_FRACTION`` of the grid; else the number of samples
    whose window sums are within it).
    Margins (relative 1e-6, absolute 1e-12 of the total and 2^-100 per sample) cover float32
    rounding of e, the sums' order and a zero threshold (levels in float32's lowest cell)."""
    r = st.plan.radius
    H = s.hs.arr
    if H is None or min(H.shape) < 2 * r + 1:
        return None
    with st.tick("p3 window bound"):
        idx = [np.asarray(-np.arange(n) + 2 * (n // 2)) % n for n in H.shape]
        h = H.astype(np.float64)
        e = h * h
        e += np.square(h[np.ix_(*idx)])
        e *= 0.5
        del h
        budget = _budget(st, s)
        lim = budget * (1.0 + 1e-6) + 1e-12 * float(e.sum()) + st.n3 * 2.0**-100
        small = e[_box_sums(e, r) <= lim]
        k = int(filters.MIN_MARKED_FRACTION * st.n3)
        if small.size <= k:
            return int(small.size)
        least = np.sort(np.partition(small, k)[: k + 1])  # the k + 1 smallest energies
        n = int(np.searchsorted(np.cumsum(least), lim, side="right"))
        return n if n <= k else int(small.size)


def _threshold(st: _State, s: _Spec1, si: int) -> None:
    plan, pool = st.plan, st.pool
    Nz = plan.padded[0]
    r = plan.radius
    budget = _budget(st, s)
    if s.emax <= 0.0:
        s.thr, s.ones = 0.0, True
        return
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
        with st.tick("p3 energy"):
            E = _energy(s.hs, range(z0 - 2 * r, z1 + 2 * r), plan.padded, pool, "E0")
        with parallel_section(), st.tick("p3 opening+hist"):
            K._opening_hist(E, r, tab, lo_l, 1.0 / step, _NBINS, wts, acc, cnt, _chunks(m))
        del E
        st.report(0.6 + 0.2 * (si + z1 / half) / len(st.specs), "marks")
    energy = acc.sum(axis=(0, 1))
    cum = np.cumsum(energy)
    ok = np.nonzero(cum <= budget)[0]
    s.thr = 0.0 if len(ok) == 0 else 2.0 ** (lo_l + ok[-1] * step)
    # at most this many samples can be marked: pass 4 marks L <= thr, which lie in the
    # float32 cells whose lowest value is <= thr
    s.mark_bound = int(cnt.sum(axis=0)[_CELL_LOWEST <= s.thr].sum())


# ----------------------------------------------------------------------------- storage
def _db_sum(*dbs) -> float:
    """Errors in dB added as energies (-inf: none)."""
    e = sum(10.0 ** (d / 10.0) for d in dbs if d is not None and math.isfinite(d))
    return 10.0 * math.log10(e) if e > 0 else -math.inf


def _choose_encoding(st: _State) -> None:
    """The FFT tail and the storage, from the predicted worst-view errors: aliasing of the
    filter used, the periodised band-limited tails (aliasing.tail_db), float16
    rounding; each choice is the cheapest whose predictions, summed, stay ``_MARGIN_DB`` below
    the preset's bound (the tail: the preset's, else the smallest of ``_TAILS``; the storage:
    float16, else float32); the plan follows the storage."""
    cfg, plan = st.cfg, st.plan
    N3 = st.n3
    bare = []
    for s in st.specs:
        if s.energy > 0 and s.h2 > 0:
            bare.append(
                2.0**-11 * math.sqrt(s.h2 / N3) * filters.rms_response(plan.padded, plan.flt) / math.sqrt(s.energy)
            )
    st.has_pred = bool(bare)
    st.bare_db = 20.0 * math.log10(max(bare)) if bare else -math.inf
    st.pred_db = 20.0 * math.log10(_F16_C * max(bare)) if bare else -math.inf
    alias = st.alias_db if st.alias_db is not None else -math.inf
    if plan.flt != cfg.filter and st.energies is not None:  # the upgraded filter's own prediction
        alias = aliasing.predict_db(st.energies, plan.shape, plan.padded, plan.flt)
    target = cfg.bound_db - _MARGIN_DB

    memo, kernels = {}, {}

    def tail_pred(t):  # the periodised tails (axis views, oblique views' envelope), from the projections
        if t not in memo:
            memo[t] = aliasing.tail_db(st.proj, cfg.spacing, t, kernels)
        return memo[t]

    st.tail = cfg.tail
    if not cfg.tail_fixed and _db_sum(alias, tail_pred(st.tail)) > target:
        ladder = [t for t in _TAILS if t > cfg.tail] or [cfg.tail]
        st.tail = next((t for t in ladder if _db_sum(alias, tail_pred(t)) <= target), ladder[-1])
    if st.chv is not None:
        st.chan_tails = _channel_tails(st, alias, target, kernels)
    pred32 = _db_sum(alias, tail_pred(st.tail))
    pred16 = _db_sum(pred32, st.pred_db)
    storage = cfg.storage
    if storage == "auto":  # float16 where it keeps the bound, or where float32 would not help
        rescues = pred32 <= target or pred16 - pred32 >= _F32_GAIN_DB
        storage = "float16" if pred16 <= target or not rescues else "float32"
    st.storage = storage
    pred = pred16 if storage == "float16" else pred32

    def r(v, n=2):
        return round(v, n) if v is not None and math.isfinite(v) else None

    st.accuracy = {
        "aliasing_predicted_db": r(alias),
        "tail_predicted_db": r(tail_pred(st.tail)),
        "predicted_db": r(pred),
        "margin_db": r(cfg.bound_db - pred),
        "required_margin_db": _MARGIN_DB,
        "bound_kept": bool(pred <= target),
    }
    if not cfg.tail_fixed:  # views below the voxel: their own tails (planning.zoom_tail)
        with st.tick("zoom tails"):
            other = _db_sum(alias, st.pred_db if storage == "float16" else None)
            st.zoom_tails, zoomed = aliasing.zoom_table(st.proj, cfg.spacing, st.tail, other, target)
        st.accuracy.update(zoomed=zoomed, zoomed_bound_kept=all(z["kept"] for z in zoomed))
    if storage != plan.storage:
        st.plan = plan.replace(storage=storage)
        check_room(st.plan, cfg.path)


def _channel_tails(st: _State, alias: float, target: float, memo: dict) -> dict:
    """The channel views' tails (:func:`fvr_numba.channels.pack_tails`): the Gram matrices of the
    axis views' exact images and tail errors over the stored arrays (D and the stored channels,
    from their pass-1 projections) for each tail of D's ladder below D's own, so that a view
    predicts its outputs' tails as D's is (:func:`fvr_numba.channels.view_tail`).  None are
    computed where D's tail is fixed or is the ladder's first (no view can take less).  Both
    terms of :func:`fvr_numba.aliasing.tail_db`: the axis views' (``tail_grams``) and the oblique
    views' phase envelope (``envelope_grams``, reusing D's prediction's kernels in ``memo``), as
    further views."""
    cfg = st.cfg
    ladder = [cfg.tail] + [t for t in _TAILS if t > cfg.tail]
    below = [] if cfg.tail_fixed else [t for t in ladder if t < st.tail]
    GX = GE = None
    if below:
        with st.tick("channel tails"):
            projs = [st.proj] + [s.proj for s in st.specs if s.chan is not None]
            GX, GE = aliasing.tail_grams(projs, cfg.spacing, below)
            EX, EE = aliasing.envelope_grams(projs, cfg.spacing, below, memo)
            GX, GE = np.concatenate([GX, EX]), np.concatenate([GE, EE], axis=1)
    return _channels.pack_tails(GX, GE, below, st.tail, target, alias, aliasing.OBLIQUE_DB)


# ----------------------------------------------------------------------------- pass 4
def _encode_setup(st: _State) -> None:
    """The scales (powers of two), the stored threshold and whether marks are computed."""
    cfg = st.cfg
    st.scales = []
    for s in st.specs:
        gn = st.gnorm if s.name == "grad" else 1.0  # (the channels are normalised as D)
        if st.storage == "float16":
            st.scales.append(2.0 ** math.floor(math.log2(_F16_TARGET / s.hmax)) if s.hmax > 0 else 1.0 / (st.norm * gn))
        else:  # physical units where they are safe (then bit-identical to no normalisation)
            st.scales.append(1.0 / (st.norm * gn) if st.k_exp == 0 else 1.0)
    st.thr_s = st.specs[0].thr * st.scales[0] ** 2
    st.thr_guard = st.thr_s * _GUARD * _GUARD  # the top of the guard band (pass 4 clears marks below it)
    st.thr_stored = st.thr_s * _GUARD  # its middle: render's test (see _GUARD)
    st.marked = 0
    live = [s for s in st.specs if not s.ones and s.chan is None]  # a zero spectrum marks everything (as before)
    # marks that render would not use (at most MIN_MARKED_FRACTION of the samples, by pass 3's
    # bound) are not computed: the spectrum is then encoded as without adaptive filtering
    # (with shading a sample is marked where both spectra are weak: the smaller bound holds)
    bounds = [s.mark_bound for s in live]
    st.mark_bound = min(bounds) if live and None not in bounds else None
    st.marks = st.adaptive and not (
        cfg.marks != "always" and st.mark_bound is not None and st.mark_bound <= filters.MIN_MARKED_FRACTION * st.n3
    )


def _encode_pass(st: _State) -> None:
    """Pass 4: marks and the float16 / float32 encoding, slab by slab, into the sink."""
    st.report(0.8, "encode")
    _encode_setup(st)
    plan = st.plan
    Nz = plan.padded[0]
    code = np.uint16 if st.storage == "float16" else np.uint32
    arrays = _sink_arrays(st, st.storage)
    extra = 0 if st.cfg.info_json == "{}" else len(st.cfg.info_json)  # room for the caller's provenance
    extra += 0 if st.chan_tails is None else len(json.dumps(st.chan_tails)) + 1024  # the channel views' tails
    reserve = HEADER_RESERVE + -(-extra // 4096) * 4096
    st.sink = SpectrumSink(arrays, st.cfg.path, reserve, block=st.sink_block)  # (too small for float32: its own)
    st.sink_block = None
    for z0 in range(0, Nz, plan.sz3):
        z1 = min(Nz, z0 + plan.sz3)
        _encode_slab(st, z0, z1, code)
        st.report(0.8 + 0.2 * z1 / Nz, "encode")
    st.pool = None
    for s in st.specs:
        st.sink.write(s.name, np.zeros(layout.LANES, code))
        if s.hs is not None:
            s.hs.close()
    st.lap("pass4")


def _encode_slab(st: _State, z0: int, z1: int, code) -> None:
    plan, pool, specs = st.plan, st.pool, st.specs
    _, Ny, Nx = plan.padded
    r = plan.radius
    m = z1 - z0
    sd = specs[0]
    live = [s for s in specs if not s.ones and s.chan is None]
    mk = None
    E0 = None
    if st.marks:
        mk = pool.get("mk", (m, Ny, Nx), np.uint8)
        if not live:
            mk[:] = 1
            cnt = m * Ny * Nx
        else:
            with st.tick("p4 energy"):
                Es = [_energy(s.hs, range(z0 - r, z1 + r), plan.padded, pool, f"E{q}") for q, s in enumerate(live)]
            if sd in live:
                E0 = Es[0]
            with parallel_section(), st.tick("p4 marks"):
                cnt = int(
                    K._dilate_marks(Es[0], r, live[0].thr, Es[-1], live[-1].thr, len(Es) > 1, mk, _chunks(m)).sum()
                )
            del Es
        st.marked += cnt
        if E0 is None:
            E0 = _energy(sd.hs, range(z0 - r, z1 + r), plan.padded, pool, "E0")
    for si, s in enumerate(specs):
        Hs = s.hs.view(z0, z1)
        if Hs is None:
            Hs = s.hs.read_planes(range(z0, z1), pool.get("H", (m, Ny, Nx), np.float32))
        direct = st.sink.slot(s.name, m * Ny * plan.stride)
        rows = (
            direct.reshape(m, Ny, plan.stride) if direct is not None else pool.get("rows", (m, Ny, plan.stride), code)
        )
        sc = st.scales[si]
        with parallel_section(), st.tick("p4 encode"):
            if st.storage == "float16":
                if si == 0 and st.marks:
                    K._encode16_rows(Hs, sc, E0, r, mk, True, st.thr_s, st.thr_guard, plan.halo, rows)
                else:
                    K._encode16_rows(Hs, sc, Hs, 0, _NOMARKS, False, 0.0, 0.0, plan.halo, rows)
            else:
                mode = (1 if st.marks else 2) if si == 0 else 0
                K._encode32_rows(Hs, sc, mk if mk is not None else _NOMARKS, mode, plan.halo, rows)
        if direct is None:
            st.sink.write(s.name, rows)
        del Hs, rows, direct


# ----------------------------------------------------------------------------- the result
def _info(st: _State) -> dict:
    """``spec.info``: what prepare chose and measured (provenance), then the caller's keys."""
    cfg, specs, N3 = st.cfg, st.specs, st.n3
    info = {"hd_max": st.hd, "threshold": math.ldexp(specs[0].thr, 2 * st.e), "small_weight": st.c_small}
    if cfg.shading:
        info["grad"] = {"threshold": math.ldexp(specs[1].thr, 2 * (st.e + st.eg))}
    info["marked_fraction"] = (st.marked / N3) if st.marks else 0.0
    if st.adaptive:
        bound_f = None if st.mark_bound is None else st.mark_bound / N3
        info["marks"] = {"computed": bool(st.marks), "at_most": bound_f}
    if cfg.units is not None:
        info.update(drr.spectrum_info(cfg.units, cfg.bone))
    if st.chv is not None:
        info["channels"] = {"kind": st.chv.kind, "names": list(st.chv.names)}
    info["storage"] = {
        "requested": cfg.storage,
        "stored": st.storage,
        "bound_db": cfg.bound_db,
        "float16_predicted_db": round(st.pred_db, 2) if st.has_pred else None,
        "float16_bare_db": round(st.bare_db, 3) if st.has_pred else None,
        **st.accuracy,
    }
    info["tail"] = {"preset": filters.PRESETS[cfg.quality].tail, "used": st.tail}
    if st.chan_tails is not None:  # each channel's own view's tail (a combination's: at render)
        meta = dict(st.chv.meta(), tails=st.chan_tails)
        info["tail"]["channels"] = _channels.channel_tails(meta, st.tail)
        info["tail"]["views_below"] = st.chan_tails["ladder"]
    info["filter_choice"] = st.filter_choice
    info["prepare"] = {
        "seconds": round(time.perf_counter() - st.t_start, 3),
        "temp_on_disk": bool(st.plan.temp_on_disk),
        "slab_bytes": st.plan.slab_bytes,
        "pass_seconds": {k: round(v, 3) for k, v in st.t_pass.items()},
        "trace": {k: round(v, 4) for k, v in st.trace.items()},
    }
    info.update(cfg.info)
    return info


def _assemble(st: _State) -> Spectrum:
    """The :class:`Spectrum` (its typed encoding, its info) and, with a path, its file."""
    cfg, plan = st.cfg, st.plan
    encoding = Encoding(
        exponent=int(st.k_exp),
        threshold_stored=float(st.thr_stored),
        small_weight=float(st.c_small),
        marked_fraction=float((st.marked / st.n3) if st.marks else 0.0),
        tail=float(st.tail),
        zoom_tails=st.zoom_tails,
    ).check()
    spec = Spectrum(
        shape=plan.shape,
        padded=plan.padded,
        filter=plan.flt,
        quality=cfg.quality,
        storage=st.storage,
        data=None,
        scale=st.scales[0] * st.norm,
        grad=None,
        grad_scale=(st.scales[1] * st.norm * st.gnorm) if cfg.shading else 1.0,
        background=st.offset,
        adaptive_db=cfg.adaptive_db,
        spacing=cfg.spacing,
        info=_info(st),
        encoding=encoding,
    )
    if st.chv is not None:
        meta = st.chv.meta()
        meta["scales"] = {s.name: st.scales[i] * st.norm for i, s in enumerate(st.specs) if s.chan is not None}
        meta["tails"] = st.chan_tails
        spec.channel_meta = meta
    arrs = st.sink.finish(spec._header())
    st.sink = None
    spec.data = arrs["data"]
    spec.grad = arrs.get("grad")
    spec.channel_data = {k: v for k, v in arrs.items() if k.startswith("ch")}
    return spec


# ----------------------------------------------------------------------------- helpers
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
