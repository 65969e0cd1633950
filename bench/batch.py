"""Batches of views: render_many in threads against the loop of render, Dask workers, and a
throughput model checked against both.

    python -m bench.batch [--quick] [--out DIR] [--no-results] [--max-wait S]

1. In process, the 256^3 MRI head (``../shared/data``), preset ``balanced``, views fitted to the
   image (the volume's diagonal spans it, as ``fvr batch`` and the service do): views/s of the
   loop ``[render(v) for v in views]`` and of ``render_many(threads=1, 2)``, alternated round by
   round, at 256^2 and 512^2, plain and shaded (depth cue 0.5 + ambient 0.15 + 3 lights); and where a
   view's time goes (per-view Python plan, slice kernel, inverse FFT, the rest), from the loop.
2. Dask (LocalCluster, worker processes, one thread each): views/s of a 256^2 batch into zarr
   with 1 and 2 workers (with Numba's kernels on 1 thread per worker, and on the default 2),
   against ``render_many`` in process into the same zarr layout; per-chunk overhead (the
   workers' wall time not spent in tasks) and a no-op task's round trip.
3. The model: a worker renders r views/s on one core and pays o seconds per chunk outside its
   task, so k workers give k * c / (c / r + o) views/s (c views per chunk) until the output's
   write bandwidth (bytes per view x views/s) or the scheduler's task rate binds; each node
   reads the spectrum file once (page cache, shared by its worker processes).  Checked against
   the 2-worker run, then applied on paper to 100 workers, 10^6 views at 256^2 of a 400^3 map
   (its per-core rate measured here on a 400^3 volume).

Writes ``bench/out/batch.json`` and ``batch.md`` and appends the table to ``bench/RESULTS.md``
(not with ``--quick``, whose 24^3 phantom and small counts only smoke-test the code).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

import fvr_numba as fvr
from bench import common
from fvr_numba import batch, extraction, filters, layout, poses, rendering
from fvr_numba.prep_plan import padded_grid

COMMAND = "python -m bench.batch"
LIGHTS = [
    fvr.Light(direction=(1.0, 0.0, 0.0), color=(1.0, 0.15, 0.15)),
    fvr.Light(direction=(-0.5, 0.866, 0.0), color=(0.15, 1.0, 0.15)),
    fvr.Light(direction=(-0.5, -0.866, 0.0), color=(0.15, 0.15, 1.0)),
]
SHADED = dict(depth_cue=0.5, ambient=0.15, lights=LIGHTS)


def _tree_cpu() -> float:
    """CPU seconds of this process and all its descendants (the Dask workers) so far."""
    try:
        import psutil

        me = psutil.Process()
        total = 0.0
        for q in [me] + me.children(recursive=True):
            try:
                t = q.cpu_times()
                total += t.user + t.system
            except psutil.Error:
                pass
        return total
    except ImportError:
        t = os.times()
        return t.user + t.system + t.children_user + t.children_system


def _busy_cpu() -> float:
    """CPU seconds all cores spent busy so far (/proc/stat)."""
    return common._ticks()[0] / os.sysconf("SC_CLK_TCK")


#: Set by ``--quick`` (a smoke test of the code, not a measurement): each measurement runs once,
#: however disturbed, instead of again while other processes load the machine.
_ONE_TRY = False


def timed(fn, tries: int = 3, max_other: float = 0.2):
    """(seconds, share of the cores other processes used meanwhile, fn's result): ``fn`` is run
    again (up to ``tries`` times; once under ``--quick``) while that share exceeds ``max_other``;
    the least disturbed run is kept.  "Other" excludes this process and its children (the Dask
    workers)."""
    if _ONE_TRY:
        tries = 1
    best = None
    ncpu = os.cpu_count() or 1
    for _ in range(tries):
        b0, m0 = _busy_cpu(), _tree_cpu()
        t = time.perf_counter()
        out = fn()
        wall = time.perf_counter() - t
        other = max(0.0, ((_busy_cpu() - b0) - (_tree_cpu() - m0)) / max(wall * ncpu, 1e-9))
        if best is None or other < best[1]:
            best = (wall, other, out)
        if other <= max_other:
            break
    return best


def fit_pixel(spec, size: int) -> float:
    """The pixel size at which the volume's physical diagonal spans ``size`` pixels."""
    p0 = min(spec.spacing)
    return p0 * max(fvr.default_size(spec.shape, p0, spec.spacing)) / size


# ---------------------------------------------------------------------------- 1. in process
def in_process(spec, sizes, counts, rounds, quick):
    rows = []
    for size, n in zip(sizes, counts):
        views = fvr.View.from_matrices(poses.random_rotations(n, seed=size))
        for mode, kw in (("plain", {}), ("shaded", SHADED)):
            kw = dict(kw, pixel_size=fit_pixel(spec, size))
            fvr.render_many(spec, views[:4], size, threads=2, **kw)  # compiled, warm

            def loop():  # the previous render_many: out[k] = render(v), one view after another
                out = np.empty((n,) + fvr.render(spec, views[0], size, **kw).shape, np.float32)
                for k, v in enumerate(views):
                    out[k] = fvr.render(spec, v, size, **kw)

            fns = {
                "loop": loop,
                "threads=1": lambda: fvr.render_many(spec, views, size, threads=1, **kw),
                "threads=2": lambda: fvr.render_many(spec, views, size, threads=2, **kw),
                "threads=2 k1": lambda: fvr.render_many(spec, views, size, threads=2, kernel_threads=1, **kw),
                "threads=3": lambda: fvr.render_many(spec, views, size, threads=3, **kw),
            }
            ts = {k: [] for k in fns}
            others = []
            for _ in range(rounds):
                for k, fn in fns.items():
                    wall, other, _ = timed(fn, tries=5)
                    ts[k].append(wall)
                    others.append(other)
            row = {
                "size": size,
                "mode": mode,
                "views": n,
                "other_load_max": max(others),
                "other_load_median": float(np.median(others)),
            }
            for k, t in ts.items():
                row[k] = n / float(np.median(t))
            row["speedup_2"] = row["threads=2"] / row["loop"]
            _, other_bd, bd = timed(lambda: breakdown(spec, views[: min(n, 32)], size, kw), tries=5)
            row.update(bd, other_load_breakdown=other_bd)
            rows.append(row)
            print(
                f"  {size}^2 {mode}: loop {row['loop']:.0f}, threads=1 {row['threads=1']:.0f}, threads=2 "
                f"{row['threads=2']:.0f}, threads=2 kernel 1 {row['threads=2 k1']:.0f}, threads=3 "
                f"{row['threads=3']:.0f} views/s ({row['speedup_2']:.2f}x)",
                flush=True,
            )
    return rows


def breakdown(spec, views, size, kw):
    """ms per view of the loop in: the per-view plan (Python/numpy), the slice kernel, the
    inverse FFT, and the rest (checks, accumulation, paste, clip), timed by wrapping them."""
    acc = {"plan": 0.0, "kernel": 0.0, "fft": 0.0}
    orig_plan, orig_ks, orig_fft = (
        rendering.plan_view,
        extraction.KS,
        rendering.sfft,
    )  # (the slice kernel is called in extraction)

    def timed(name, fn):
        def w(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                acc[name] += time.perf_counter() - t

        return w

    class _KS:
        _extract = staticmethod(timed("kernel", orig_ks._extract))

    class _FFT:
        irfft2 = staticmethod(timed("fft", orig_fft.irfft2))

    rendering.plan_view, extraction.KS, rendering.sfft = timed("plan", orig_plan), _KS, _FFT
    try:
        t = time.perf_counter()
        for v in views:
            fvr.render(spec, v, size, **kw)
        total = time.perf_counter() - t
    finally:
        rendering.plan_view, extraction.KS, rendering.sfft = orig_plan, orig_ks, orig_fft
    n = len(views)
    out = {f"ms_{k}": 1e3 * acc[k] / n for k in acc}
    out["ms_total"] = 1e3 * total / n
    out["ms_rest"] = out["ms_total"] - sum(out[f"ms_{k}"] for k in acc)
    return out


# ---------------------------------------------------------------------------- 2. Dask
def _noop(i):
    return i


def dask_runs(spec_path, spec, n, size, chunk, configs, tmp: Path):
    from distributed import Client, LocalCluster

    from fvr_numba._jit import EnvironKept

    R = poses.random_rotations(n, seed=1)
    pix = fit_pixel(spec, size)
    rows = []
    # in process, into the same zarr layout (render_many writes whole chunks as they finish)
    import zarr

    for th, kt in ((1, None), (2, None), (2, 1)):
        z = zarr.create_array(
            store=str(tmp / f"inproc{th}{kt}.zarr"),
            shape=(n, size, size),
            chunks=(chunk, size, size),
            dtype="float32",
            compressors=None,
            fill_value=0.0,
        )
        fvr.render_many(spec, R[:chunk], size, pixel_size=pix, threads=th, kernel_threads=kt)
        dt, other, _ = timed(
            lambda: fvr.render_many(spec, R, size, pixel_size=pix, threads=th, kernel_threads=kt, out=z)
        )
        label = f"in process, render_many threads={th}" + (f", kernel_threads={kt}" if kt else "") + " -> zarr"
        rows.append({"config": label, "workers": 0, "views_per_s": n / dt, "wall_s": dt, "other_load": other})
        print(f"  {label}: {n / dt:.0f} views/s", flush=True)
    # one cluster for every configuration, grown to each one's worker count (configs in increasing
    # order): a worker process costs ~3 CPU-s to start and load the kernels, and the timed batches
    # are the same on a fresh worker as on one that rendered the warm batch before
    kept = EnvironKept()  # the nannies write OMP_NUM_THREADS etc. into this process's environment
    cluster = LocalCluster(
        n_workers=configs[0][0],
        threads_per_worker=1,
        processes=True,
        dashboard_address=":0",
        silence_logs=logging.ERROR,
    )
    client = Client(cluster)
    try:
        for k, numba_threads in configs:
            rows.append(_dask_config(client, cluster, k, numba_threads, spec_path, R, tmp, chunk, size, pix))
    finally:
        client.close()
        cluster.close()
        kept.close()
    return rows


def _dask_config(client, cluster, k, numba_threads, spec_path, R, tmp, chunk, size, pix) -> dict:
    """One Dask row: the cluster grown to ``k`` workers, a warm batch, then the timed one."""
    if len(client.scheduler_info()["workers"]) < k:
        cluster.scale(k)
        client.wait_for_workers(k, timeout=120)

    def run(views, out):
        return batch.render(
            spec_path,
            views,
            out,
            client=client,
            chunk=chunk,
            size=size,
            pixel_size=pix,
            progress=None,
            kernel_threads=numba_threads,
        )

    run(R[: 2 * k * chunk], tmp / f"warm{k}{numba_threads}.zarr")  # every worker loads the kernels, maps the spectrum
    t = time.perf_counter()
    m = 200
    client.gather(client.map(_noop, range(m), pure=False))
    noop_ms = 1e3 * (time.perf_counter() - t) / m
    runs = iter(range(10))
    _, other, res = timed(lambda: run(R, tmp / f"dask{k}{numba_threads}-{next(runs)}.zarr"))
    tasks = res.tasks
    busy = sum(t["total_s"] for t in tasks)
    nc = len(tasks)
    row = {
        "config": f"Dask, {k} worker{'s' if k > 1 else ''} x 1 thread, Numba threads "
        f"{numba_threads or 'default (' + str(os.cpu_count()) + ')'}",
        "workers": k,
        "numba_threads": numba_threads or os.cpu_count(),
        "views_per_s": res.views_per_second,
        "wall_s": res.seconds,
        "chunks": nc,
        "task_views_per_s": sum(t["views"] for t in tasks) / busy * 1.0,
        "render_s_per_chunk": float(np.mean([t["render_s"] for t in tasks])),
        "write_s_per_chunk": float(np.mean([t["write_s"] for t in tasks])),
        "load_s_per_chunk": float(np.mean([t["load_s"] for t in tasks])),
        "overhead_s_per_chunk": max(0.0, (res.seconds * k - busy) / nc),
        "noop_task_ms": noop_ms,
        "spectrum_loads": int(sum(t["loaded_spectrum"] for t in tasks)),
        "other_load": other,
    }
    print(
        f"  {row['config']}: {row['views_per_s']:.0f} views/s, overhead {1e3 * row['overhead_s_per_chunk']:.0f} "
        f"ms/chunk, no-op task {noop_ms:.1f} ms",
        flush=True,
    )
    return row


# ---------------------------------------------------------------------------- 3. model
def per_core_rate(spec, size, n, kernel_threads=1):
    """Views/s of the loop of render with Numba on ``kernel_threads`` threads (1: one core), and
    the share of the cores other processes used meanwhile."""
    import numba

    views = fvr.View.from_matrices(poses.random_rotations(n, seed=3))
    pix = fit_pixel(spec, size)
    old = numba.get_num_threads()
    numba.set_num_threads(kernel_threads)
    try:
        fvr.render(spec, views[0], size, pixel_size=pix)

        def loop():
            for v in views:
                fvr.render(spec, v, size, pixel_size=pix)

        wall, other, _ = timed(loop)
        return n / wall, other
    finally:
        numba.set_num_threads(old)


def spectrum_bytes(n: int, quality: str = "balanced", shading: bool = False) -> int:
    """The stored bytes of an n^3 volume's float16 spectrum (what a node reads once)."""
    flt = filters.make_filter(quality)
    (N,) = padded_grid((n,), flt.sigma)
    b = (N * N * (N + layout.halo_for(flt.width)) + layout.LANES) * 2
    return b * (2 if shading else 1)


def model(r, overhead, write, chunk, k, bytes_per_view=0, write_Bps=None):
    """Views/s of k workers: each chunk of c views costs c / r (rendering), the write (the
    measured per-chunk ``write`` s, or the chunk's share of an aggregate write bandwidth,
    whichever is longer) and ``overhead`` s outside the task."""
    w = write
    if write_Bps:
        w = max(w, k * chunk * bytes_per_view / write_Bps)
    return k * chunk / (chunk / r + w + overhead)


def paper(
    r_worker,
    overhead,
    write,
    chunk=64,
    workers=100,
    views=10**6,
    size=256,
    n=400,
    cores_per_node=4,
    scheduler_tasks_per_s=1000.0,
    write_GBps=(1.0, 10.0),
):
    per_view = size * size * 4
    rate = model(r_worker, overhead, write, chunk, workers)
    out = {
        "workers": workers,
        "views": views,
        "size": size,
        "n": n,
        "chunk": chunk,
        "per_worker_views_per_s": r_worker,
        "compute_views_per_s": rate,
        "compute_s": views / rate,
        "tasks": views / chunk,
        "tasks_per_s_needed": rate / chunk,
        "scheduler_tasks_per_s_assumed": scheduler_tasks_per_s,
        "spectrum_bytes": spectrum_bytes(n),
        "nodes": math.ceil(workers / cores_per_node),
        "result_bytes_per_view": per_view,
        "result_bytes_total": per_view * views,
        "write_GBps_needed": rate * per_view / 1e9,
        "write_bound": {},
    }
    out["spectrum_bytes_all_nodes"] = out["spectrum_bytes"] * out["nodes"]
    for bw in write_GBps:
        r = model(r_worker, overhead, write, chunk, workers, per_view, bw * 1e9)
        out["write_bound"][f"{bw:g} GB/s"] = {"views_per_s": r, "seconds": views / r}
    return out


# ---------------------------------------------------------------------------- report
def markdown(res) -> str:
    m = res["machine"]
    s = common.header_md("Batches of views (bench.batch)", res["command"], m)
    s += (
        f"Volume: {res['volume']}; spectrum {res['spectrum_MB']:.0f} MB (float16, `balanced`). Views fitted "
        f"to the image (the diagonal spans it). Views/s are medians of {res['rounds']} alternated rounds.\n\n"
    )
    s += "**In process: `render_many` against the loop of `render`** (views/s)\n\n"
    s += common.md_table(
        res["in_process"],
        [
            "size",
            "mode",
            "views",
            "loop",
            "threads=1",
            "threads=2",
            "threads=2 k1",
            "threads=3",
            "speedup_2",
            "other_load_median",
            "other_load_max",
        ],
        [
            "size",
            "mode",
            "views",
            "loop",
            "render_many threads=1",
            "threads=2",
            "threads=2, kernel_threads=1",
            "threads=3",
            "threads=2 / loop",
            "others' load (median)",
            "(max)",
        ],
    )
    s += (
        "\n(The loop is the previous `render_many`: `out[k] = render(v)` view after view. All columns are timed "
        "round by round in turn.)\n"
    )
    s += "\n**Where a view's time goes** (the loop, ms per view)\n\n"
    s += common.md_table(
        res["in_process"],
        ["size", "mode", "ms_total", "ms_plan", "ms_kernel", "ms_fft", "ms_rest", "other_load_breakdown"],
        [
            "size",
            "mode",
            "total",
            "plan (numpy)",
            "slice kernel (2 threads)",
            "inverse FFT (1 thread)",
            "rest",
            "others' load",
        ],
    )
    s += f"\n**Dask** ({res['dask_views']} views at {res['dask_size']}^2, chunks of {res['chunk']}, zarr uncompressed)\n\n"
    s += common.md_table(
        res["dask"],
        [
            "config",
            "views_per_s",
            "wall_s",
            "overhead_s_per_chunk",
            "render_s_per_chunk",
            "write_s_per_chunk",
            "noop_task_ms",
            "other_load",
        ],
        [
            "run",
            "views/s",
            "wall s",
            "overhead s/chunk",
            "render s/chunk",
            "write s/chunk",
            "no-op task ms",
            "others' load",
        ],
    )
    s += (
        "\n(Overhead per chunk: the workers' wall time not spent inside tasks, over the chunks. Each worker maps the "
        "spectrum once, in the untimed warm-up batch before these. Others' load: the share of the cores other "
        "processes used during the run; a run was repeated, up to 3 times, while it was above 20 %.)\n"
    )
    md = res["model"]
    s += (
        f"\n**Model.** k workers render k c / (c / r + w + o) views/s: c = {res['chunk']} views per chunk, r = "
        f"{md['r_worker']:.0f} views/s the rendering rate of one worker inside its tasks (1-worker run, Numba on one "
        f"thread; in process the same loop renders {md['r_core']:.0f} views/s on one core), w = {md['write']:.3f} s "
        f"to write a chunk ({res['chunk'] * res['dask_size'] ** 2 * 4 / 1e6:.1f} MB uncompressed), o = {md['overhead_1']:.3f} s per chunk outside the task. "
        f"It gives {md['pred_1']:.0f} views/s for 1 worker (measured {md['meas_1']:.0f}) and predicts "
        f"{md['pred_2']:.0f} for 2 (measured {md['meas_2']:.0f}, {md['meas_2'] / md['pred_2']:.0%}: with 2 workers "
        f"the scheduler, the client and the other sessions share the same 2 cores, o rose to "
        f"{md['overhead_2']:.3f} s and a chunk's rendering to {md['render_s_2']:.3f} s).\n\n"
    )
    p = res["paper"]
    s += (
        f"**On paper: {p['workers']} workers, {p['views']:.0e} views at {p['size']}^2 of a {p['n']}^3 map.** One core "
        f"renders {md['r400_core']:.0f} views/s at {p['size']}^2 of a {p['n']}^3 volume (measured here, against "
        f"{md['r_core']:.0f} for the volume above: a fitted view's slice has about as many samples as the image has "
        f"pixels, whatever n; the spectrum it gathers from is {p['spectrum_bytes'] / 1e6:.0f} MB instead of "
        f"{res['spectrum_MB']:.0f}), so a "
        f"worker {p['per_worker_views_per_s']:.0f} views/s; with the 2-worker run's o and w: "
        f"{p['compute_views_per_s']:,.0f} views/s, {p['compute_s']:.0f} s for the batch, {p['tasks']:.0f} tasks "
        f"({p['tasks_per_s_needed']:.0f} tasks/s, {'under' if p['tasks_per_s_needed'] < p['scheduler_tasks_per_s_assumed'] else 'OVER'} "
        f"the ~{p['scheduler_tasks_per_s_assumed']:.0f} tasks/s a Dask scheduler sustains; a larger chunk divides it). "
        f"Each of the {p['nodes']} nodes ({p['workers'] // p['nodes']} workers each) reads the "
        f"{p['spectrum_bytes'] / 1e6:.0f} MB spectrum once ({p['spectrum_bytes_all_nodes'] / 1e9:.1f} GB from shared storage "
        f"in all; each node's page cache then serves its workers). Results: {p['result_bytes_per_view'] / 1e3:.0f} kB per "
        f"view, {p['result_bytes_total'] / 1e9:.0f} GB in all, {p['write_GBps_needed']:.1f} GB/s at that rate -- more "
        f"than most shared filesystems take, so the output's bandwidth binds: "
    )
    s += "; ".join(
        f"at {bw} {v['views_per_s']:,.0f} views/s, {v['seconds']:.0f} s" for bw, v in p["write_bound"].items()
    )
    s += ". (float16 output, fewer pixels or compression move that bound.)\n\n"
    s += res["notes"] + "\n"
    return s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(ap)
    ap.add_argument("--no-results", action="store_true", help="do not append to bench/RESULTS.md")
    ap.add_argument("--max-wait", type=float, default=120.0, help="seconds to wait for a quiet machine first")
    args = ap.parse_args(argv)
    quick = args.quick
    global _ONE_TRY
    _ONE_TRY = quick
    mach = common.machine_now()
    mach["quiet_wait"] = None if quick else common.wait_for_quiet(max_wait=args.max_wait)
    if quick:
        vol, name = common.quick_volume(24), "ct_box phantom 24^3 (quick)"
        sizes, counts, rounds = (32, 48), (8, 4), 1
        dask_n, dask_size, chunk, configs = 24, 32, 4, [(1, 1), (2, 1)]
    else:
        vol = common.load_mri()
        if vol is None:
            raise SystemExit("mri_head_256x256x256_uint8.npz not found in ../shared/data")
        name = "MRI head 256^3 (uint8, voxel grid)"
        sizes, counts, rounds = (256, 512), (192, 96), 3
        dask_n, dask_size, chunk, configs = 2048, 256, 64, [(1, 1), (1, None), (2, 1), (2, None)]
    print(f"bench.batch: {name}", flush=True)
    spec = fvr.prepare(vol, shading=True)
    plain = fvr.prepare(vol)
    tmp = Path(tempfile.mkdtemp(prefix="fvr-bench-batch-"))
    try:
        spec_path = plain.save(tmp / "vol.fvr")
        print("1. in process", flush=True)
        rows = in_process(spec, sizes, counts, rounds, quick)
        print("2. Dask", flush=True)
        drows = dask_runs(spec_path, plain, dask_n, dask_size, chunk, configs, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print("3. model", flush=True)
    ncpu = os.cpu_count()
    r_core, other1 = per_core_rate(plain, dask_size, 16 if quick else 128)
    r_core2, other2 = per_core_rate(plain, dask_size, 16 if quick else 128, kernel_threads=2)
    by = {(r["workers"], r.get("numba_threads")): r for r in drows if r["workers"]}
    one, two = by[(1, 1)], by[(2, 1)]
    r_w = chunk / one["render_s_per_chunk"]  # one worker's rendering rate inside its tasks
    md = {
        "r_core": r_core,
        "r_core_other_load": other1,
        "r_2threads": r_core2,
        "r_2threads_other_load": other2,
        "r_worker": r_w,
        "overhead_1": one["overhead_s_per_chunk"],
        "write": one["write_s_per_chunk"],
        "pred_1": model(r_w, one["overhead_s_per_chunk"], one["write_s_per_chunk"], chunk, 1),
        "meas_1": one["views_per_s"],
        "pred_2": model(r_w, one["overhead_s_per_chunk"], one["write_s_per_chunk"], chunk, 2),
        "meas_2": two["views_per_s"],
        "overhead_2": two["overhead_s_per_chunk"],
        "render_s_2": two["render_s_per_chunk"],
    }
    if quick:
        r400_core, n400 = r_core, 24
    else:
        from scipy import ndimage

        big = ndimage.zoom(vol, 400 / 256, order=1)
        spec400 = fvr.prepare(big)
        del big
        r400_core, n400 = per_core_rate(spec400, 256, 128)[0], 400
        del spec400
    md["r400_core"] = r400_core
    md["r400_worker"] = r_w * r400_core / r_core  # the worker rate, scaled as the per-core rate scales
    pp = paper(md["r400_worker"], two["overhead_s_per_chunk"], two["write_s_per_chunk"], chunk=64, n=n400)
    dd = {(r["workers"], r.get("numba_threads")): r["views_per_s"] for r in drows if r["workers"]}
    notes = (
        "Notes: the machine has 2 cores, shared with other sessions' tests and benchmarks (the 'others' load' "
        "columns: rows with a high share are disturbed, whatever their medians say). A parallel kernel waits at "
        "its end for its slowest thread, so kernels on more threads than free cores lose a scheduler time slice "
        "per view: 2 Dask workers with Numba's default 2 kernel threads each (4 threads on 2 cores) rendered "
        "{d22:.0f} views/s against {d21:.0f} with one kernel thread each; one worker alone rendered {d12:.0f} with "
        "2 kernel threads and {d11:.0f} with one. In this run's loop at {sz}^2: {r1:.0f} views/s with one "
        "kernel thread (others' load {o1:.0%}), {r2:.0f} with two ({o2:.0%}). Hence `batch.render`'s "
        "`kernel_threads=1` (one single-threaded worker process per core; Dask's nanny also sets "
        "OMP_NUM_THREADS=1 in its workers). render_many's threads keep Numba's setting unless `kernel_threads` is "
        "given: one view's kernel, another's FFT and a third's numpy plan overlap (the kernels are `nogil` and "
        "pocketfft releases the GIL; on the `workqueue` layer the kernels are serialised). The gain is bounded by "
        "the serial share of a view: the slice kernel is already parallel, so only the FFT, the plan and the rest "
        "overlap."
    ).format(
        r1=r_core,
        o1=other1,
        r2=r_core2,
        o2=other2,
        sz=dask_size,
        d22=dd.get((2, ncpu), float("nan")),
        d21=dd.get((2, 1), float("nan")),
        d12=dd.get((1, ncpu), float("nan")),
        d11=dd.get((1, 1), float("nan")),
    )
    res = {
        "machine": common.finish(mach),
        "command": COMMAND + (" --quick" if quick else ""),
        "volume": name,
        "spectrum_MB": plain.nbytes / 1e6,
        "rounds": rounds,
        "in_process": rows,
        "dask": drows,
        "dask_views": dask_n,
        "dask_size": dask_size,
        "chunk": chunk,
        "model": md,
        "paper": pp,
        "notes": notes,
    }
    name_out = "batch-quick" if quick else "batch"
    text = markdown(res)
    common.save_to(args.out, name_out, res, text)
    if not quick and not args.no_results:
        with open(common.ROOT / "bench" / "RESULTS.md", "a") as fh:
            fh.write("\n" + text)
    print(text)
    return res


if __name__ == "__main__":
    main()
