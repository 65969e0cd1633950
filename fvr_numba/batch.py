"""Batches of views on a Dask cluster, written to a zarr array chunk by chunk.

    import fvr_numba as fvr
    from fvr_numba import batch, poses
    spec.save("head.fvr")
    res = batch.render("head.fvr", poses.random_rotations(100_000, seed=0), out="views.zarr",
                       client="tcp://scheduler:8786", chunk=64, size=256, drr=True)

How it works:

* The spectrum travels as a **path**, never as data: every worker process memory-maps the same
  saved spectrum file once (a per-process cache keyed by path, mtime and size) and renders from
  the page cache, which the processes of a node share.  The file (and the output) must be on a
  filesystem every worker sees under the same path.
* The poses are checked once on the client (finite, (N, 3) degrees or (N, 3, 3) proper
  rotations; :mod:`fvr_numba.poses`) and go out in chunks of ``chunk`` views, one task per
  chunk.  A task renders its views with :func:`fvr_numba.render_many` and writes them straight
  into its chunk of the zarr array at ``out`` (shape (N, H, W), (N, H, W, 3) with lights, or
  (N, C, H, W) with ``channels=True``; float32, chunks of ``chunk`` views); the client never
  receives images.
* Channel spectra (:mod:`fvr_numba.channels`): ``weights=``, ``transfer=``, ``channels=True``
  and a materials DRR's ``drr=True, kvp=, filtration=, detector=`` (or ``kev=``) are view
  options like the others, checked once on the client; the fingerprint holds what they resolve
  to (the outputs' coefficients and the beam's tables).
* Completion is recorded per chunk by a marker file ``out/.fvr/done/<chunk>`` written only
  after the chunk's data.  A re-run with the same spectrum, poses and options renders only the
  chunks without a marker (a worker that died mid-write leaves none, so its chunk is redone);
  Dask itself re-runs the tasks of a worker that dies (``distributed.scheduler.allowed-failures``)
  and, with ``retries``, tasks that raise.  ``out/.fvr/poses.npy`` keeps the (N, 3, 3) poses
  and the array's ``fvr_batch`` attribute a fingerprint of spectrum, poses and options, so a
  re-run with anything else is refused instead of mixing images.
* ``client``: ``None`` starts a LocalCluster of ``workers`` processes (one thread each) for the
  call, a ``distributed.Client`` is used as it is, a string is a scheduler address
  (``tcp://host:8786``), reached within ``timeout`` seconds or refused.

Everything that can be checked is checked before any work starts and before anything is
written: the spectrum file, the poses, the view options, an existing output's shape, chunks and
fingerprint, and the scheduler's address.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import _compat
from . import poses as _poses
from .spectrum import MAGIC, Spectrum, SpectrumFileError, header_digest
from .view import View

DEFAULT_CHUNK = 64
_MARKERS = Path(".fvr") / "done"
_POSES = Path(".fvr") / "poses.npy"
_ATTR = "fvr_batch"


class BatchError(RuntimeError):
    """Some chunks of a batch failed; the others are written and marked.  ``result`` holds the
    :class:`BatchResult`; a re-run renders only the missing chunks."""

    def __init__(self, message, result):
        super().__init__(message)
        self.result = result


class SchedulerUnreachable(ConnectionError):
    """The Dask scheduler at the given address did not answer within the timeout."""


@dataclass
class BatchResult:
    path: Path
    shape: tuple
    chunk: int
    chunks_total: int
    chunks_skipped: int  # already written by an earlier run
    chunks_rendered: int = 0
    chunks_failed: list = field(default_factory=list)
    views_rendered: int = 0
    seconds: float = 0.0
    tasks: list = field(default_factory=list)  # what each task reported (timings, worker pid)

    @property
    def views_per_second(self) -> float:
        return self.views_rendered / self.seconds if self.seconds > 0 else float("nan")


# ---------------------------------------------------------------------------- worker side
_SPECTRA: dict = {}  # per worker process: (path, mtime_ns, size) -> Spectrum (memory-mapped)


def spectrum_identity(path) -> str:
    """A digest of a spectrum file's header (shape, parameters and the CRC-32 of every array):
    equal for equal files, without reading the arrays (:func:`fvr_numba.spectrum.header_digest`)."""
    return header_digest(path)


def cached_spectrum(path, identity: str | None = None) -> tuple[Spectrum, bool]:
    """(the memory-mapped spectrum at ``path``, whether this call loaded it): loaded and its
    checksums verified once per process, again only when the file's mtime or size changes.
    With ``identity`` the file must still be the one the batch was started with."""
    p = str(Path(path).resolve())
    st = os.stat(p)
    key = (p, st.st_mtime_ns, st.st_size)
    spec = _SPECTRA.get(key)
    if spec is not None:
        return spec, False
    if identity is not None and spectrum_identity(p) != identity:
        raise SpectrumFileError(f"{Path(p).name} changed since the batch was started")
    spec = Spectrum.load(p, mmap=True, verify=True)
    for k in [k for k in _SPECTRA if k[0] == p]:
        del _SPECTRA[k]  # an older version of the same file
    _SPECTRA[key] = spec
    return spec, True


def _render_chunk(task: dict) -> dict:
    """One task: render views c0..c1 of the batch and write them into the output's chunk,
    then the chunk's completion marker."""
    import zarr

    from .rendering import Renderer

    t0 = time.perf_counter()
    hook = task.get("hook")
    c = task["chunk"]
    if hook is not None:
        hook(c, "start")
    spec, loaded = cached_spectrum(task["spectrum"], task["identity"])
    t1 = time.perf_counter()
    views = [View._from_checked(r) for r in task["matrices"]]
    imgs = Renderer(spec, task["size"], **task["options"]).many(
        views, threads=task["threads"], kernel_threads=task["kernel_threads"]
    )
    t2 = time.perf_counter()
    arr = zarr.open_array(store=task["out"], mode="r+")
    arr[task["c0"] : task["c0"] + len(views)] = imgs
    t3 = time.perf_counter()
    if hook is not None:
        hook(c, "written")
    info = {
        "chunk": c,
        "views": len(views),
        "load_s": t1 - t0,
        "render_s": t2 - t1,
        "write_s": t3 - t2,
        "loaded_spectrum": loaded,
        "pid": os.getpid(),
        "host": socket.gethostname(),
    }
    _write_marker(Path(task["out"]), c, info)
    info["total_s"] = time.perf_counter() - t0
    return info


def _write_marker(out: Path, c: int, info: dict) -> None:
    d = out / _MARKERS
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / f".{c}.tmp-{os.getpid()}"
    tmp.write_text(json.dumps(info))
    os.replace(tmp, d / str(c))


def done_chunks(out) -> set:
    """Indices of the chunks of the batch output at ``out`` whose completion marker exists."""
    d = Path(out) / _MARKERS
    if not d.is_dir():
        return set()
    return {int(f.name) for f in d.iterdir() if f.name.isdigit()}


# ---------------------------------------------------------------------------- client side
def _options_key(options: dict) -> str:
    """A deterministic text of the view options (Lights and tuples by repr)."""

    def norm(v):
        if isinstance(v, (list, tuple)):
            return [norm(x) for x in v]
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, (np.floating, np.integer)):
            return v.item()
        if isinstance(v, (str, int, float, bool)) or v is None:
            return v
        if isinstance(v, dict):  # channel weights, filtration: order-free, keys as text
            return sorted([[repr(k) if not isinstance(k, str) else k, norm(x)] for k, x in v.items()])
        return repr(v)

    return json.dumps({k: norm(options[k]) for k in sorted(options)}, sort_keys=True)


def _channel_key(renderer) -> bytes:
    """What the renderer makes of the channel options (:mod:`fvr_numba.channel_render`): the
    coefficients of its outputs and the beam's (w, mu) table, so that a batch resumed with other
    weights, another transfer function or another beam (or the same kVp whose tables changed
    with spekpy or xraydb) is refused instead of mixing images."""
    cp = renderer.chplan
    if cp is None:
        return b"plain"
    parts = [b"images" if cp.images else b"view", np.ascontiguousarray(cp.M, np.float64).tobytes()]
    if cp.beam is not None:
        parts += [np.ascontiguousarray(a, np.float64).tobytes() for a in cp.beam]
    return b"\1".join(parts)


def _count(name, v, lo=1) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


def _existing(out: Path, shape, chunk, fingerprint):
    """Check an existing output against this batch; returns its chunk length along axis 0."""
    import zarr

    try:
        arr = zarr.open_array(store=str(out), mode="r")
    except Exception as exc:  # zarr raises several kinds for "not an array here"
        raise ValueError(
            f"{out} exists and is not a zarr array ({type(exc).__name__}: {exc}); choose another output or remove it"
        ) from None
    if tuple(arr.shape) != tuple(shape) or np.dtype(arr.dtype) != np.float32:
        raise ValueError(
            f"{out} exists with shape {tuple(arr.shape)} {arr.dtype}; this batch needs "
            f"{tuple(shape)} float32: choose another output or pass overwrite=True"
        )
    if chunk is not None and arr.chunks[0] != chunk:
        raise ValueError(
            f"{out} exists with chunks of {arr.chunks[0]} views, not {chunk}: pass chunk=None "
            f"(or {arr.chunks[0]}) to continue it"
        )
    old = (arr.attrs.get(_ATTR) or {}).get("fingerprint")
    if old != fingerprint:
        raise ValueError(
            f"{out} exists but was written for another spectrum, other poses or other view "
            f"options (channel weights, transfer function and beam included): choose another output "
            f"or pass overwrite=True"
        )
    return int(arr.chunks[0])


def _connect(client, workers, timeout):
    """-> (client, things to close afterwards)."""
    from distributed import Client, LocalCluster

    if client is None:
        import logging

        from ._jit import EnvironKept

        n = _count("workers", workers) if workers is not None else (os.cpu_count() or 1)
        kept = EnvironKept()  # the nannies write OMP_NUM_THREADS etc. into this process's environment
        cluster = LocalCluster(
            n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=logging.ERROR
        )
        c = Client(cluster)
        return c, [c, cluster, kept]
    if isinstance(client, str):
        try:
            c = Client(client, timeout=timeout)
        except (OSError, TimeoutError) as exc:
            raise SchedulerUnreachable(
                f"cannot reach the Dask scheduler at {client} within {timeout:g} s ({type(exc).__name__}: {exc})"
            ) from None
        return c, [c]
    if isinstance(client, Client):
        return client, []
    raise TypeError(f"client must be None, a distributed.Client or a scheduler address, got {type(client).__name__}")


def print_progress(done: int, total: int, stage: str = "chunks", *, out=None) -> None:
    """The batch's default progress: a bar of chunks on stderr (``progress(done, total, stage)``)."""
    _bar(done, total, out=out or sys.stderr)


def render(
    spectrum_path,
    poses,
    path="views.zarr",
    *,
    client=None,
    chunk=None,
    size=None,
    workers=None,
    timeout: float = 10.0,
    retries: int = 1,
    progress=print_progress,
    threads: int = 1,
    kernel_threads=1,
    overwrite: bool = False,
    compressors=None,
    out=_compat._MISSING,
    **view_options,
) -> BatchResult:
    """Render every pose of ``poses`` from the spectrum file ``spectrum_path`` on a Dask cluster
    into the zarr array at ``path``; returns a :class:`BatchResult` (counts and timings).

    ``poses``: anything :func:`fvr_numba.poses.as_matrices` takes (a pose file, (N, 3) degrees,
    (N, 3, 3) matrices, Views, a scipy Rotation).  ``size`` and ``**view_options`` are those of
    :func:`fvr_numba.render` (``pixel_size``, ``center``, ``depth_cue``, ``ambient``, ``lights``,
    ``preview``, ``clip``, ``drr``, ``mu_water``, ...), the channel options of a channel
    spectrum among them (``weights``, ``transfer``, ``channels=True``: (N, C, H, W) images;
    ``kvp``, ``filtration``, ``detector``, ``kev`` of a materials DRR).  ``chunk``: views per task and per zarr
    chunk (default 64, or the existing output's).  ``threads``: :func:`render_many` threads per
    task; ``kernel_threads``: Numba threads per rendering thread (default 1, right for one
    single-threaded worker process per core; None keeps Numba's default of all cores).
    ``retries``: re-runs of a task that raised.  ``progress``: ``callable(done, total, stage)``
    after each chunk (default :func:`print_progress`, a bar on stderr; None: quiet; the old
    True / False still work, deprecated).  ``compressors``: zarr's (default none: raw float32
    chunks).  ``overwrite=True`` replaces an output of another batch.  ``out=`` is the
    deprecated spelling of ``path``.

    Raises ``ValueError``/``TypeError`` for bad input, :class:`SchedulerUnreachable`, or
    :class:`BatchError` when some chunks failed (the rest are written; run again to finish).
    """
    path = _compat.renamed("batch.render", "out", "path", out, path, default="views.zarr")
    if progress is True or progress is False:
        _compat.warn_deprecated("batch.render(progress=True/False) is deprecated: pass a callable or None")
        progress = print_progress if progress else None
    return _render(
        spectrum_path,
        poses,
        path,
        client=client,
        chunk=chunk,
        size=size,
        workers=workers,
        timeout=timeout,
        retries=retries,
        progress=_compat.progress_caller(progress, "batch.render", "done_total"),
        threads=threads,
        kernel_threads=kernel_threads,
        overwrite=overwrite,
        compressors=compressors,
        view_options=view_options,
    )


def _render(
    spectrum_path,
    poses,
    out,
    *,
    client=None,
    chunk=None,
    size=None,
    workers=None,
    timeout: float = 10.0,
    retries: int = 1,
    progress=None,
    threads: int = 1,
    kernel_threads=1,
    overwrite: bool = False,
    compressors=None,
    view_options=None,
    hook=None,
) -> BatchResult:
    """:func:`render` with checked arguments; ``hook(chunk, stage)`` runs in the tasks (the
    tests' fault injection, :mod:`fvr_numba.testing.batch_hooks`)."""
    from .rendering import Renderer

    view_options = dict(view_options or {})
    t_start = time.perf_counter()
    sp = Path(spectrum_path)
    if not sp.is_file():
        raise ValueError(f"no such spectrum file: {sp}")
    sp = sp.resolve()
    identity = spectrum_identity(sp)
    spec = Spectrum.load(sp, mmap=True, verify=False)  # the header and geometry; no data read
    R = _poses.as_matrices(poses)
    if chunk is not None:
        chunk = _count("chunk", chunk)
    threads = _count("threads", threads)
    if kernel_threads is not None:
        kernel_threads = _count("kernel_threads", kernel_threads)
    retries = _count("retries", retries, lo=0)
    renderer = Renderer(spec, size, **view_options)  # every option checked here
    shape = (len(R),) + renderer.shape
    out = Path(out)
    fingerprint = hashlib.sha256(
        b"\0".join(
            [
                identity.encode(),
                np.ascontiguousarray(R).tobytes(),
                repr(shape).encode(),
                _options_key(dict(view_options, size=size)).encode(),
                _channel_key(renderer),
            ]
        )
    ).hexdigest()
    fresh = True
    if out.exists() and not overwrite:
        chunk = _existing(out, shape, chunk, fingerprint)
        fresh = False
    chunk = chunk or DEFAULT_CHUNK
    n_chunks = -(-len(R) // chunk)
    done = set() if fresh else done_chunks(out) & set(range(n_chunks))
    todo = [c for c in range(n_chunks) if c not in done]
    result = BatchResult(path=out, shape=shape, chunk=chunk, chunks_total=n_chunks, chunks_skipped=len(done))
    if not todo:
        result.seconds = time.perf_counter() - t_start
        return result

    cl, closers = _connect(client, workers, timeout)
    futures = {}
    try:
        if fresh:
            attrs = {
                "fingerprint": fingerprint,
                "spectrum": str(sp),
                "views": len(R),
                "chunk": chunk,
                "options": json.loads(_options_key(dict(view_options, size=size))),
            }
            _create_output(out, shape, chunk, R, compressors, attrs)
        token = uuid.uuid4().hex[:8]
        for c in todo:
            c0 = c * chunk
            task = {
                "chunk": c,
                "c0": c0,
                "matrices": R[c0 : c0 + chunk],
                "spectrum": str(sp),
                "identity": identity,
                "out": str(out.resolve()),
                "size": size,
                "threads": threads,
                "kernel_threads": kernel_threads,
                "options": dict(view_options),
                "hook": hook,
            }
            f = cl.submit(_render_chunk, task, key=f"fvr-chunk-{token}-{c}", retries=retries, pure=False)
            futures[f] = c
        _gather(futures, result, progress, t_start)
    except BaseException:  # an interrupt: running tasks may still finish and mark their chunks
        for f in futures:
            f.cancel()
        raise
    finally:
        for obj in closers:
            try:
                obj.close()
            except Exception:  # pragma: no cover - closing a dead cluster
                pass
    result.seconds = time.perf_counter() - t_start
    if result.chunks_failed:
        c, err = result.chunks_failed[0]
        raise BatchError(
            f"{len(result.chunks_failed)} of {len(todo)} chunks failed (first: chunk {c}: {err}); the "
            f"other {result.chunks_rendered} are written -- run again to render the missing ones",
            result,
        )
    return result


def _create_output(out: Path, shape, chunk: int, R, compressors, attrs: dict) -> None:
    """A fresh zarr array at ``out`` (replacing what is there) with the batch's fingerprint in
    its attributes, and the poses beside it."""
    import shutil

    import zarr

    if out.exists():
        shutil.rmtree(out) if out.is_dir() else out.unlink()
    zarr.create_array(
        store=str(out),
        shape=shape,
        chunks=(chunk,) + shape[1:],
        dtype="float32",
        compressors=compressors,
        fill_value=0.0,
        zarr_format=3,
        attributes={_ATTR: attrs},
    )
    (out / _POSES).parent.mkdir(parents=True, exist_ok=True)
    np.save(out / _POSES, R)


def _gather(futures: dict, result: BatchResult, progress, t0: float) -> None:
    from distributed import as_completed

    total = len(futures)
    k = 0
    for f in as_completed(list(futures)):
        c = futures[f]
        k += 1
        if f.status == "finished":
            info = f.result()
            result.tasks.append(info)
            result.chunks_rendered += 1
            result.views_rendered += info["views"]
        else:
            try:
                exc = f.exception()
            except Exception as e:  # cancelled
                exc = e
            result.chunks_failed.append((c, f"{type(exc).__name__}: {exc}"))
        f.release()
        if progress is not None:
            progress(k, total, "chunks")


def _bar(i: int, n: int, out=sys.stderr) -> None:
    width = 30
    done = int(width * i / n)
    out.write(f"\r[{'#' * done}{'.' * (width - done)}] {i}/{n} chunks")
    if i == n:
        out.write("\n")
    out.flush()


def open_views(out):
    """The batch output at ``out`` as (zarr array of images, (N, 3, 3) poses, set of done chunks)."""
    import zarr

    out = Path(out)
    return zarr.open_array(store=str(out), mode="r"), np.load(out / _POSES), done_chunks(out)


# ---------------------------------------------------------------------------- helpers of `fvr batch`
def is_spectrum_file(path) -> bool:
    """True when ``path`` is a saved spectrum (by its magic bytes, whatever its suffix)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def _file_key(path) -> dict:
    st = Path(path).stat()
    return {"path": str(Path(path).resolve()), "bytes": st.st_size, "mtime_ns": st.st_mtime_ns}


def _channels_key(channels: dict) -> dict:
    """The prepare's channel keywords as the source key holds them (a label file by its path,
    size and mtime, as the volume)."""
    out = {}
    for k, v in sorted(channels.items()):
        if k == "labels" and isinstance(v, (str, os.PathLike)):
            v = _file_key(v)
        elif isinstance(v, np.ndarray):
            v = hashlib.sha256(np.ascontiguousarray(v).tobytes()).hexdigest() + str(v.shape)
        elif isinstance(v, tuple):
            v = list(v)
        out[k] = v
    return out


def spectrum_for(
    volume_path,
    out,
    load,
    *,
    quality="balanced",
    shading=False,
    units=None,
    bone=None,
    spacing=None,
    channels=None,
    log=None,
) -> Path:
    """The spectrum file a batch of ``volume_path`` renders from: ``volume_path`` itself when it
    is a spectrum, else ``<out without suffix>.fvr`` beside the output, prepared now from
    ``load()`` -> (volume, meta) unless a spectrum of the same file (path, size, mtime) with the
    same settings is there already (its ``info["source"]`` says so).  ``channels``: the
    prepare's channel keywords (``materials``, ``labels``, ``label_mode``, ``basis``;
    :mod:`fvr_numba.channels`), part of those settings."""
    import fvr_numba as fvr

    channels = dict(channels or {})
    if volume_path != "demo" and is_spectrum_file(volume_path):
        if channels:
            raise ValueError(
                f"{Path(volume_path).name} is a prepared spectrum: {', '.join(sorted(channels))} apply to "
                "preparing a volume (its channels are the spectrum's)"
            )
        return Path(volume_path)
    target = Path(out).with_suffix(".fvr")
    if volume_path == "demo":
        src = {"path": "demo"}
    else:
        src = _file_key(volume_path)
    src.update(
        quality=quality,
        shading=bool(shading),
        units=units,
        bone=None if bone is None else list(bone),
        spacing=None if spacing is None else list(spacing),
    )
    if channels:
        src["channels"] = _channels_key(channels)
    if target.is_file() and is_spectrum_file(target):
        try:
            old = Spectrum.load(target, mmap=True, verify=False).info.get("source")
        except SpectrumFileError:
            old = None
        if old == src:
            if log:
                log(f"{target}: reusing the spectrum prepared from this volume")
            return target
    vol, meta = load()
    sp = tuple(spacing) if spacing is not None else tuple(meta.get("spacing", (1.0, 1.0, 1.0)))
    t0 = time.perf_counter()
    spec = fvr.prepare(vol, quality=quality, shading=shading, spacing=sp, units=units, bone=bone, **channels)
    spec.info["source"] = src
    spec.save(target)
    if log:
        log(f"{target}: prepared {'x'.join(map(str, vol.shape))} in {time.perf_counter() - t0:.1f} s")
    return target


def export_frames(out, *, png_dir=None, gif=None, fps=12.0, display=None, max_gif_frames=3600) -> dict:
    """Write a finished batch's views as 8-bit PNGs (``png_dir/view_000000.png``, ...) and/or an
    animated GIF, all with one display window (the automatic window of the first chunk unless
    ``display["window"]`` says otherwise), reading the output chunk by chunk."""
    from . import imaging

    arr = open_views(out)[0]
    if ((arr.attrs.get(_ATTR) or {}).get("options") or {}).get("channels"):
        raise ValueError(
            "the batch holds (N, C, H, W) channel images (channels=True): PNGs and a GIF show one image "
            "per view; render the batch with weights= (one channel or a weighted sum) to export it"
        )
    n = arr.shape[0]
    display = dict(display or {})
    step = max(1, int(arr.chunks[0]))
    first = np.asarray(arr[: min(step, n)])
    if display.get("window", "auto") == "auto":  # a DRR's (mode="drr") on the log scale, as for one view
        display["window"] = imaging.drr_window(first) if display.get("mode") == "drr" else imaging.auto_window(first)
    written = {"png": 0, "gif": 0, "window": display["window"]}
    if gif is not None and n > max_gif_frames:
        raise ValueError(f"a GIF holds at most {max_gif_frames} frames, the batch has {n}")
    frames = []
    if png_dir is not None:
        Path(png_dir).mkdir(parents=True, exist_ok=True)
    digits = max(6, len(str(n - 1)))
    for c0 in range(0, n, step):
        block = first if c0 == 0 else np.asarray(arr[c0 : c0 + step])
        for k, img in enumerate(block):
            px = imaging.to_uint8(img, **display)[0]
            if png_dir is not None:
                (Path(png_dir) / f"view_{c0 + k:0{digits}d}.png").write_bytes(imaging.encode(px, "png"))
                written["png"] += 1
            if gif is not None:
                frames.append(px)
    if gif is not None:
        Path(gif).write_bytes(imaging.gif_bytes(frames, duration_ms=int(round(1000 / fps))))
        written["gif"] = len(frames)
    return written
