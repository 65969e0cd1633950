"""The core issue's performance checks, on a 256^3 real CT at 512 x 512, preset ``balanced``.

    python -m bench.core [--quick] [--out DIR]

* median ms per view over 10 random views, alternated in one loop with the bare 512^2 inverse
  real FFT (``scipy.fft.irfft2`` of a complex64 (512, 257) array, workers=1), and their ratio
  (targets: <= 5 ms, <= 2.5x the FFT);
* ``preview=True`` ms (target <= 1.5 ms), alternated with the full render;
* ``prepare`` seconds (no shading; target <= 5 s) and its peak memory (target <= 3 GB): peak RSS
  of a fresh subprocess that loads the volume and prepares it (VmHWM, the kernel's high-water
  mark that ``resource.getrusage`` reports as ru_maxrss, read from /proc/self/status because
  ru_maxrss inherits the parent's peak), with its RSS before ``prepare`` for reference;
* stored bytes per voxel (target <= 4), float16 vs float32 storage difference (dB), the
  adaptive large-filter fraction, and the error against the exact reference (2 views);
* adaptive filtering in the paper's regime: `fast` (3^3) at its default tolerance, the
  large-filter fraction (target <= 20 %) and its cost against the exact reference (<= 1 dB);
* shape cues: depth cue + ambient + three coloured lights at 512^2 (target <= 12 ms), 1 light
  vs 3 lights time ratio (target <= 1.3), and ``render_spatial`` of the same image in the same
  run with the speed ratio (goal >= 100x).

The volume is the CThead (the paper's head, 256 x 256 x 113) zero-padded to 256^3 as in the
paper, on the voxel grid (spacing 1).  ``--quick`` runs the same code on a 24^3 phantom.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import scipy.fft as sfft

import fvr_numba as fvr
from bench import common
from fvr_numba.testing.reference import db, reference_projection

COMMAND = "python -m bench.core"

THREE_LIGHTS = [
    fvr.Light(direction=(1.0, 0.0, 0.0), color=(1.0, 0.15, 0.15)),  # red, right
    fvr.Light(direction=(-0.5, 0.866, 0.0), color=(0.15, 1.0, 0.15)),  # green, upper left
    fvr.Light(direction=(-0.5, -0.866, 0.0), color=(0.15, 0.15, 1.0)),  # blue, lower left
]
ONE_LIGHT = [fvr.Light(direction=(1.0, 0.0, 0.0), color=(1.0, 1.0, 1.0))]
CUES = dict(depth_cue=0.5, ambient=0.15)

_PREP_CHILD = r"""
import json, sys, time
import numpy as np
from bench import common
import fvr_numba as fvr
quick = {quick}
vol = common.paper_volume(quick)[0]
fvr.prepare(vol[:8, :8, :8].copy())          # load the cached kernels before measuring
import gc; gc.collect()
reset = common.reset_peak_rss()
rss0 = common.rss_bytes(); peak0 = common.peak_rss_bytes()
t = time.perf_counter()
spec = fvr.prepare(vol, quality="balanced")
dt = time.perf_counter() - t
import resource
print(json.dumps(dict(seconds=dt, peak_rss=common.peak_rss_bytes(), rss_before=rss0, reset=reset,
                      ru_maxrss=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                      peak_before=peak0, volume_bytes=int(vol.nbytes), spectrum_bytes=spec.nbytes)))
"""


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(ap)
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=5, help="passes over the views (alternated timing)")
    ap.add_argument("--error-views", type=int, default=2)
    return ap.parse_args(argv)


def _sizes(args) -> dict:
    """The run's sizes: output size, views, rounds, error views, spatial views, retries."""
    if args.quick:
        size, nviews, rounds, nerr, nspatial = (48, 48), 3, 2, 1, 2
    else:
        size, nviews, rounds, nerr, nspatial = (512, 512), args.views, args.rounds, args.error_views, 3
    return dict(size=size, nviews=nviews, rounds=rounds, nerr=nerr, nspatial=nspatial, tries=1 if args.quick else 3)


def measure_prepare(vol, quick: bool, noise: dict):
    """``prepare``'s peak memory in a fresh subprocess and its seconds (there and here): the
    ``balanced`` spectrum and the ``prepare`` entry of the results."""
    print("prepare (fresh subprocess, peak RSS) ...", flush=True)
    child = common.run_fresh(_PREP_CHILD.format(quick=quick))
    prep_times = [child["seconds"]]

    def prep():
        t = time.perf_counter()
        sp_ = fvr.prepare(vol, quality="balanced")
        return sp_, time.perf_counter() - t

    for _ in range(1 if quick else 2):
        spec, dt = common.clean(prep, tries=1 if quick else 3, stats=noise)
        prep_times.append(dt)
    out = {
        "seconds_median": float(np.median(prep_times)),
        "seconds_runs": prep_times,
        "peak_rss_bytes": child["peak_rss"],
        "rss_before_prepare_bytes": child["rss_before"],
        "peak_increase_bytes": child["peak_rss"] - child["rss_before"],
        "memory_method": "peak RSS (VmHWM of /proc/self/status, the kernel's high-water mark that getrusage's "
        "ru_maxrss reports, restarted via /proc/self/clear_refs before prepare) of a fresh "
        "subprocess: imports, volume loaded, kernels loaded, then prepare",
        "ru_maxrss_bytes": child["ru_maxrss"],
        "hwm_reset": child["reset"],
        "volume_bytes": child["volume_bytes"],
    }
    print(json.dumps(out), flush=True)
    return spec, out


def measure_render(spec, views, size, rounds: int, tries: int, noise: dict) -> dict:
    """ms per view, alternated with the bare inverse FFT (at ``size`` and on the renderer's own
    grid) and with ``preview=True``; the adaptive statistics of the first round."""
    fft_shape = (size[0], size[1] // 2 + 1)
    rng = np.random.default_rng(0)
    X = (rng.standard_normal(fft_shape) + 1j * rng.standard_normal(fft_shape)).astype(np.complex64)
    for v in views[:2]:  # warm up (compile / load the cache)
        fvr.render(spec, v, size)
        fvr.render(spec, v, size, preview=True)
    sfft.irfft2(X, s=size, workers=1)
    # the inverse FFT on the renderer's own grid (it covers the projected extent plus a margin,
    # so it can exceed 512 x 512): render minus this is the slice extraction and the rest
    _, st0 = fvr.Renderer(spec, size).render_with_stats(views[0])
    own_grid = tuple(st0["fft_shape"])
    X2 = (rng.standard_normal((own_grid[0], own_grid[1] // 2 + 1)) + 0j).astype(np.complex64)
    t_render, t_fft, t_prev, t_fft2 = [], [], [], []
    stats = []

    def round_():
        a, b, c, d, sts = [], [], [], [], []
        for v in views:
            t = time.perf_counter()
            _, st = fvr.Renderer(spec, size).render_with_stats(v)
            a.append(time.perf_counter() - t)
            t = time.perf_counter()
            sfft.irfft2(X, s=size, workers=1)
            b.append(time.perf_counter() - t)
            t = time.perf_counter()
            fvr.render(spec, v, size, preview=True)
            c.append(time.perf_counter() - t)
            t = time.perf_counter()
            sfft.irfft2(X2, s=own_grid, workers=1)
            d.append(time.perf_counter() - t)
            sts.append(st)
        return a, b, c, d, sts

    for r in range(rounds):
        a, b, c, d, sts = common.clean(round_, tries=tries, stats=noise)
        t_render += a
        t_fft += b
        t_prev += c
        t_fft2 += d
        if r == 0:
            stats = sts
    ms, fft_ms, prev_ms = common.med_ms(t_render), common.med_ms(t_fft), common.med_ms(t_prev)
    out = {
        "ms_median": ms,
        "ms_p90": float(np.percentile(t_render, 90) * 1e3),
        "ms_all": [t * 1e3 for t in t_render],
        "fft_ms_median": fft_ms,
        "fft_shape_input": list(fft_shape),
        "ratio_to_fft": ms / fft_ms,
        "own_grid": list(own_grid),
        "own_grid_fft_ms_median": common.med_ms(t_fft2),
        "extraction_and_rest_ms": ms - common.med_ms(t_fft2),
        "fvr_fft_shapes": sorted({tuple(s["fft_shape"]) for s in stats}),
        "preview_ms_median": prev_ms,
        "large_fraction_mean": float(np.mean([s["large_fraction"] for s in stats])),
        "large_fraction_min": float(np.min([s["large_fraction"] for s in stats])),
        "taps_mean": float(np.mean([s["taps"] for s in stats])),
    }
    print(json.dumps({k: v for k, v in out.items() if k != "ms_all"}), flush=True)
    return out


def measure_storage_and_accuracy(vol, spec, views, size, nerr: int):
    """float16 against float32 storage (dB, bytes per voxel) and the error against the exact
    reference: the results' entries and the reference images (reused by the adaptive step)."""
    spec32 = fvr.prepare(vol, quality="balanced", storage="float32")
    d16 = [db(fvr.render(spec, v, size), fvr.render(spec32, v, size)) for v in views]
    out = {
        "float16_vs_float32_db": {"max": float(np.max(d16)), "median": float(np.median(d16))},
        "bytes_per_voxel_float32": spec32.bytes_per_voxel,
    }
    del spec32
    print("references ...", flush=True)
    errs, refs = [], []
    for v in views[:nerr]:
        t = time.perf_counter()
        refs.append(reference_projection(vol, v.matrix, size, method="finufft"))
        errs.append(db(fvr.render(spec, v, size), refs[-1]))
        print(f"  view {v}: {errs[-1]:.1f} dB ({time.perf_counter() - t:.0f} s)", flush=True)
    out["error_db_vs_reference"] = {"views": nerr, "max": float(np.max(errs)), "all": errs}
    return out, refs


def measure_adaptive(vol, views, size, refs) -> dict:
    """The paper's regime: the 3^3 filter (`fast`) at its default tolerance; its cost is the
    error against the exact reference with and without the small filter, view by view."""
    spec_f = fvr.prepare(vol, quality="fast")
    ad = {
        "quality": "fast",
        "adaptive_db": spec_f.adaptive_db,
        "small_weight": spec_f.info["small_weight"],
        "cost_db": [],
        "large_fraction": [],
        "err_db": [],
    }
    for v, ref in zip(views[: len(refs)], refs):
        img, st = fvr.Renderer(spec_f, size).render_with_stats(v)
        full = fvr.render(spec_f, v, size, adaptive=False)
        ad["err_db"].append(db(img, ref))
        ad["cost_db"].append(db(img, ref) - db(full, ref))
        ad["large_fraction"].append(st["large_fraction"])
    # the fraction over all the timed views (the error views' are already in hand)
    ad["large_fraction_all_views"] = ad["large_fraction"] + [
        fvr.Renderer(spec_f, size).render_with_stats(v)[1]["large_fraction"] for v in views[len(refs) :]
    ]
    print(json.dumps(ad), flush=True)
    return ad


def _time_lights(spec_sh, views, size, rounds: int, tries: int, noise: dict):
    """Seconds per view with three lights and with one, alternated."""
    for v in views[:2]:
        fvr.render(spec_sh, v, size, lights=THREE_LIGHTS, **CUES)
        fvr.render(spec_sh, v, size, lights=ONE_LIGHT, **CUES)
    t3, t1 = [], []

    def cue_round():
        a, b = [], []
        for v in views:
            t = time.perf_counter()
            fvr.render(spec_sh, v, size, lights=THREE_LIGHTS, **CUES)
            a.append(time.perf_counter() - t)
            t = time.perf_counter()
            fvr.render(spec_sh, v, size, lights=ONE_LIGHT, **CUES)
            b.append(time.perf_counter() - t)
        return a, b

    for _ in range(rounds):
        a, b = common.clean(cue_round, tries=tries, stats=noise)
        t3 += a
        t1 += b
    return t3, t1


def _time_spatial(vol, spec_sh, views, size, tries: int, noise: dict):
    """The spatial twin of the same image, alternated with the frequency-domain render:
    (frequency seconds, spatial seconds, dB between them)."""
    fvr.render_spatial(vol, views[0], (8, 8), lights=THREE_LIGHTS, **CUES)  # compile
    ts_sp, ts_fr, sp_db = [], [], []

    def sp_block(v):
        fr = []
        for _ in range(5):
            t = time.perf_counter()
            a = fvr.render(spec_sh, v, size, lights=THREE_LIGHTS, **CUES)
            fr.append(time.perf_counter() - t)
        t = time.perf_counter()
        b = fvr.render_spatial(vol, v, size, lights=THREE_LIGHTS, **CUES)
        return fr, time.perf_counter() - t, db(a, b)

    for v in views:
        fr, tsp, d = common.clean(lambda: sp_block(v), tries=tries, stats=noise)
        ts_fr += fr
        ts_sp.append(tsp)
        sp_db.append(d)
    return ts_fr, ts_sp, sp_db


def measure_cues(vol, views, size, rounds: int, tries: int, nspatial: int, noise: dict):
    """Shape cues: the shaded prepare's seconds, depth cue + ambient + 3 lights against 1 light,
    and ``render_spatial`` of the same image: (prepare seconds, the ``cues`` entry, padded grid)."""
    print("shape cues ...", flush=True)
    t = time.perf_counter()
    spec_sh = fvr.prepare(vol, quality="balanced", shading=True)
    seconds = time.perf_counter() - t
    t3, t1 = _time_lights(spec_sh, views, size, rounds, tries, noise)
    ms3, ms1 = common.med_ms(t3), common.med_ms(t1)
    ts_fr, ts_sp, sp_db = _time_spatial(vol, spec_sh, views[:nspatial], size, tries, noise)
    cues = {
        "setup": "linear depth cue 0.5, ambient 0.15, red/green/blue lights perpendicular to the view, 120 deg apart",
        "ms_3_lights": ms3,
        "ms_1_light": ms1,
        "ratio_3_to_1": ms3 / ms1,
        "spatial_ms": common.med_ms(ts_sp),
        "freq_ms_same_loop": common.med_ms(ts_fr),
        "spatial_views": nspatial,
        "speed_ratio_spatial_over_freq": common.med_ms(ts_sp) / common.med_ms(ts_fr),
        "speed_ratio_vs_3light_median": common.med_ms(ts_sp) / ms3,
        "freq_vs_spatial_db": sp_db,
        "bytes_per_voxel_shading": spec_sh.bytes_per_voxel,
    }
    print(json.dumps(cues), flush=True)
    return seconds, cues, tuple(spec_sh.padded)


def checks(res: dict) -> list[dict]:
    """The verdicts against the issue's targets."""
    p, r, c, ad = res["prepare"], res["render"], res["cues"], res["adaptive_fast"]
    nviews, rounds, nerr, nspatial = (
        res["views"],
        res["rounds"],
        res["error_db_vs_reference"]["views"],
        c["spatial_views"],
    )
    fft_shape, own_grid = tuple(r["fft_shape_input"]), tuple(r["own_grid"])
    large_fast = float(np.mean(ad["large_fraction_all_views"]))
    GB = 1e9
    rows = [
        (
            f"render ms per view (median, {nviews} views x {rounds})",
            r["ms_median"],
            "<= 5 ms",
            common.verdict(r["ms_median"], 5.0),
        ),
        (f"bare irfft2 {fft_shape} complex64, workers=1, ms (same loop)", r["fft_ms_median"], "", ""),
        ("render / FFT", r["ratio_to_fft"], "<= 2.5x", common.verdict(r["ratio_to_fft"], 2.5)),
        (f"  irfft2 on the renderer's own grid {own_grid}, ms (same loop)", r["own_grid_fft_ms_median"], "", ""),
        ("  so slice extraction and the rest, ms", r["extraction_and_rest_ms"], "", ""),
        ("  taps per view (adaptive, large + small)", r["taps_mean"], "", ""),
        ("preview=True ms", r["preview_ms_median"], "<= 1.5 ms", common.verdict(r["preview_ms_median"], 1.5)),
        ("prepare s (no shading)", p["seconds_median"], "<= 5 s", common.verdict(p["seconds_median"], 5.0)),
        (
            "prepare peak RSS, GB (fresh process, VmHWM)",
            p["peak_rss_bytes"] / GB,
            "<= 3 GB",
            common.verdict(p["peak_rss_bytes"] / GB, 3.0),
        ),
        ("  of which before prepare, GB", p["rss_before_prepare_bytes"] / GB, "", ""),
        (
            "stored bytes per voxel (float16)",
            res["bytes_per_voxel"],
            "<= 4",
            common.verdict(res["bytes_per_voxel"], 4.0),
        ),
        ("float16 vs float32 storage, dB (worst view)", res["float16_vs_float32_db"]["max"], "", ""),
        ("adaptive large-filter fraction (mean)", r["large_fraction_mean"], "", ""),
        (
            f"adaptive, `fast` at its default {ad['adaptive_db']:g} dB: large-filter fraction (mean of {nviews} views)",
            large_fast,
            "<= 0.2",
            common.verdict(large_fast, 0.2),
        ),
        (
            f"  its cost against the exact reference, dB (worst of {nerr})",
            float(np.max(ad["cost_db"])),
            "<= 1 dB",
            common.verdict(float(np.max(ad["cost_db"])), 1.0),
        ),
        (f"error vs exact reference, dB (worst of {nerr})", res["error_db_vs_reference"]["max"], "", ""),
        ("depth cue + ambient + 3 lights, ms", c["ms_3_lights"], "<= 12 ms", common.verdict(c["ms_3_lights"], 12.0)),
        ("3 lights / 1 light", c["ratio_3_to_1"], "<= 1.3", common.verdict(c["ratio_3_to_1"], 1.3)),
        (f"render_spatial same image, ms ({nspatial} views)", c["spatial_ms"], "", ""),
        (
            "spatial / frequency (same loop)",
            c["speed_ratio_spatial_over_freq"],
            ">= 100x (goal)",
            common.verdict(c["speed_ratio_spatial_over_freq"], 100.0, le=False),
        ),
    ]
    return [dict(check=a, value=b, target=t, verdict=v) for a, b, t, v in rows]


def report(res: dict, padded) -> str:
    """The Markdown of ``core.md``."""
    mach, noise, size = res["machine"], res["noise"], res["size"]
    md = common.header_md("Core performance checks (bench.core)", res["command"], mach)
    md += (
        f"Volume: {res['volume']}, output {size[0]}x{size[1]}, `balanced`; padded grid {tuple(padded)}.  Medians; each "
        f"timed round is repeated (up to 3 times) while other processes use > 20 % of the cores "
        f"({noise.get('retries', 0)} retries in {noise.get('blocks', 0)} blocks, {noise.get('still_disturbed', 0)} still "
        f"disturbed).\n\n"
    )
    md += common.md_table(res["checks"], ["check", "value", "target", "verdict"])
    return md


def main(argv=None):
    args = _parse(argv)
    quick = args.quick
    mach = common.start(quick)
    vol, name = common.paper_volume(quick)
    z = _sizes(args)
    size = z["size"]
    views = common.random_views(z["nviews"], seed=0)
    res = {
        "machine": mach,
        "command": COMMAND + (" --quick" if quick else ""),
        "volume": name,
        "shape": list(vol.shape),
        "size": list(size),
        "quality": "balanced",
        "views": z["nviews"],
        "rounds": z["rounds"],
    }
    noise = {}
    spec, res["prepare"] = measure_prepare(vol, quick, noise)
    res["bytes_per_voxel"] = spec.bytes_per_voxel
    res["spectrum_bytes"] = spec.nbytes
    res["padded"] = list(spec.padded)
    res["render"] = measure_render(spec, views, size, z["rounds"], z["tries"], noise)
    acc, refs = measure_storage_and_accuracy(vol, spec, views, size, z["nerr"])
    res.update(acc)
    res["adaptive_fast"] = measure_adaptive(vol, views, size, refs)
    del spec  # free it before the shaded spectrum is made
    res["prepare_shading_seconds"], res["cues"], padded = measure_cues(
        vol, views, size, z["rounds"], z["tries"], z["nspatial"], noise
    )
    res["checks"] = checks(res)
    res["noise"] = noise
    common.finish(mach)
    md = report(res, padded)
    common.save_to(args.out, "core" + ("-quick" if quick else ""), res, md)
    print(md)
    return res


if __name__ == "__main__":
    main()
