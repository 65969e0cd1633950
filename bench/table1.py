"""The paper's Table 1 (effect of adaptive filtering, rendering times), on the real data.

    python -m bench.table1 [--quick] [--out DIR] [--views 3] [--error-views 2]

For the CThead (1 x 1 x 2 mm voxels), the engine and the teapot of ../shared/data, each at its
own size and zero-padded (centred) to the nearest 2^k cube as the paper did, and for the large
filters of ``fast`` (3 x 3 x 3, the paper's) and ``balanced`` (5 x 5 x 5):

* samples on the slice and filter taps (the paper's "filtering operations") with the large
  filter, without and with adaptive filtering, and the ratio of taps;
* ms per view of the frequency-domain render, shaded and depth cued (one white light from the
  right, ambient 0.15, linear depth cue 0.5, as the paper's figure 7), at 512^2 and at the
  volume's own size (n x n, n its largest axis), with adaptive filtering (and without, 512^2);
* ms per view of ``render_spatial`` of the same image (same cues, same sizes), timed in the
  same loop, view by view;
* the error in dB of adaptive against non-adaptive (plain projection and shaded image) and of
  both against the exact reference (plain projection, FINUFFT 1e-10).

The paper's own numbers (IRIS Crimson, 50 MHz R4000) are printed beside it.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import fvr_numba as fvr
from bench import common
from fvr_numba.preparation import ADAPTIVE_DB
from fvr_numba.testing.reference import db, reference_projection

COMMAND = "python -m bench.table1"
LIGHT = [fvr.Light(direction=(1.0, 0.0, 0.0), color=(1.0, 1.0, 1.0))]
CUES = dict(depth_cue=0.5, ambient=0.15, lights=LIGHT)
#: (label, preset, adaptive tolerance): the presets' defaults; `fast` (its 3x3x3 filter at -22 dB)
#: is the paper's regime, `balanced` at -25 dB shows what a looser tolerance buys with a 5^3 filter
CONFIGS = (("fast", "fast", "auto"), ("balanced", "balanced", "auto"), ("balanced, adaptive -25 dB", "balanced", -25.0))
QUALITIES = ("fast", "balanced")

PAPER = [  # Totsuka & Levoy 1993, Table 1
    dict(
        data="Head",
        size="128^3",
        ops_non_adaptive=5.92e5,
        ops_adaptive=1.01e5,
        ratio=0.171,
        freq_s=0.54,
        spatial_s=3.15,
    ),
    dict(
        data="Teapot",
        size="256^3",
        ops_non_adaptive=1.81e6,
        ops_adaptive=2.33e5,
        ratio=0.129,
        freq_s=1.77,
        spatial_s=24.29,
    ),
    dict(
        data="Turbine",
        size="256^3",
        ops_non_adaptive=1.85e6,
        ops_adaptive=3.00e5,
        ratio=0.162,
        freq_s=2.03,
        spatial_s=24.38,
    ),
]


def volumes(quick: bool):
    """(name, volume, spacing) at own size and padded to a 2^k cube."""
    if quick:
        v = common.quick_volume(24)[2:22]  # 20 x 24 x 24: padding does something
        raw = [("phantom", v, (1.0, 1.0, 1.0))]
    else:
        raw = []
        for name, load, sp in (
            ("CThead", common.load_cthead, (2.0, 1.0, 1.0)),
            ("engine", common.load_engine, (1.0, 1.0, 1.0)),
            ("teapot", common.load_teapot, (1.0, 1.0, 1.0)),
        ):
            v = load()
            if v is None:
                print(f"{name} not found in ../shared/data: skipped", flush=True)
                continue
            raw.append((name, v, sp))
    out = []
    for name, v, sp in raw:
        out.append((name, "own", v, sp))
        out.append((name, "2^k cube", common.pad_cube_pow2(v), sp))
    return out


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(ap)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--error-views", type=int, default=2)
    return ap.parse_args(argv)


def _prepare_all(vol, sp) -> dict:
    """The spectra, shaded, keyed (label, tolerance): each preset at its default (tolerance
    None) and each of CONFIGS."""
    specs = {}
    for q, ad in [(q, None) for q in QUALITIES] + [(c[0], c[2]) for c in CONFIGS]:
        t = time.perf_counter()
        specs[q, ad] = fvr.prepare(
            vol,
            quality=q if ad is None else {c[0]: c[1] for c in CONFIGS}[q],
            shading=True,
            adaptive_db=ad,
            spacing=sp,
        )
        print(f"  prepare {q} adaptive={ad}: {time.perf_counter() - t:.1f} s", flush=True)
    return specs


def _time_views(vol, sp, specs, views, big, own, tries: int, noise: dict):
    """All of it per view, alternated: the seconds ``T`` by key, the adaptive and non-adaptive
    statistics ``st`` and the shaded adaptive-vs-non dB, by configuration."""
    preset = {c[0]: c[1] for c in CONFIGS}
    tol = {c[0]: c[2] for c in CONFIGS}
    T = {
        k: []
        for k in ["spatial_big", "spatial_own"] + [f"{q}_{w}" for q in preset for w in ("a_big", "a_own", "na_big")]
    }
    st = {q: {"a": [], "na": []} for q in preset}
    shaded_ad_vs_na = {q: [] for q in preset}

    def block(v):
        T_ = {k: [] for k in T}
        out = {}
        for q in preset:
            for _ in range(3):
                t = time.perf_counter()
                ia, sa = fvr.Renderer(specs[q, tol[q]], big, **CUES).render_with_stats(v)
                T_[f"{q}_a_big"].append(time.perf_counter() - t)
                t = time.perf_counter()
                fvr.render(specs[q, tol[q]], v, own, **CUES)
                T_[f"{q}_a_own"].append(time.perf_counter() - t)
                t = time.perf_counter()
                ina, sna = fvr.Renderer(specs[preset[q], None], big, **CUES).render_with_stats(v)
                T_[f"{q}_na_big"].append(time.perf_counter() - t)
            out[q] = (sa, sna, db(ia, ina))
        t = time.perf_counter()
        fvr.render_spatial(vol, v, big, spacing=sp, **CUES)
        T_["spatial_big"].append(time.perf_counter() - t)
        t = time.perf_counter()
        fvr.render_spatial(vol, v, own, spacing=sp, **CUES)
        T_["spatial_own"].append(time.perf_counter() - t)
        return T_, out

    for v in views:
        T_, out = common.clean(lambda: block(v), tries=tries, stats=noise)
        for k in T:
            T[k] += T_[k]
        for q in preset:
            sa, sna, d = out[q]
            st[q]["a"].append(sa)
            st[q]["na"].append(sna)
            shaded_ad_vs_na[q].append(d)
    return T, st, shaded_ad_vs_na


def _errors(vol, sp, specs, views, big, quick: bool) -> dict:
    """The plain projection's errors: adaptive vs non-adaptive and both vs the exact reference."""
    preset = {c[0]: c[1] for c in CONFIGS}
    tol = {c[0]: c[2] for c in CONFIGS}
    err = {q: {"a_vs_na": [], "a_vs_ref": [], "na_vs_ref": []} for q in preset}
    for v in views:
        t = time.perf_counter()
        ref = reference_projection(vol, v.matrix, big, method="direct" if quick else "finufft", spacing=sp)
        print(f"  reference {time.perf_counter() - t:.0f} s", flush=True)
        for q in preset:
            a = fvr.render(specs[q, tol[q]], v, big)
            na = fvr.render(specs[preset[q], None], v, big)
            err[q]["a_vs_na"].append(db(a, na))
            err[q]["a_vs_ref"].append(db(a, ref))
            err[q]["na_vs_ref"].append(db(na, ref))
    return err


def _row(q, spec, label, version, sp, own, T, st, shaded, err) -> dict:
    """One row of the table: configuration ``q`` (its adaptive spectrum ``spec``) on one volume."""
    sa, sna = st["a"], st["na"]
    taps_a = float(np.mean([s["taps"] for s in sa]))
    taps_na = float(np.mean([s["taps"] for s in sna]))
    row = dict(
        data=label,
        version=version,
        spacing="x".join(f"{x:g}" for x in sp[::-1]),
        quality=q,
        filter=f"{spec.filter.width}^3",
        padded="x".join(map(str, spec.padded[::-1])),
        samples=float(np.mean([s["large_samples"] + s["small_samples"] for s in sna])),
        large_samples_non_adaptive=float(np.mean([s["large_samples"] for s in sna])),
        large_samples_adaptive=float(np.mean([s["large_samples"] for s in sa])),
        large_fraction=float(np.mean([s["large_fraction"] for s in sa])),
        taps_non_adaptive=taps_na,
        taps_adaptive=taps_a,
        taps_ratio=taps_a / taps_na,
        fft_shape=str(sa[0]["fft_shape"]),
        ms_freq_512=common.med_ms(T[f"{q}_a_big"]),
        ms_freq_own=common.med_ms(T[f"{q}_a_own"]),
        ms_freq_512_non_adaptive=common.med_ms(T[f"{q}_na_big"]),
        ms_spatial_512=common.med_ms(T["spatial_big"]),
        ms_spatial_own=common.med_ms(T["spatial_own"]),
        own_size=f"{own[0]}^2",
        db_adaptive_vs_non=float(np.max(err["a_vs_na"])),
        db_adaptive_vs_non_shaded=float(np.max(shaded)),
        db_adaptive_vs_ref=float(np.max(err["a_vs_ref"])),
        db_non_adaptive_vs_ref=float(np.max(err["na_vs_ref"])),
        adaptive_db=spec.adaptive_db,
    )
    row["spatial_over_freq_512"] = row["ms_spatial_512"] / row["ms_freq_512"]
    row["spatial_over_freq_own"] = row["ms_spatial_own"] / row["ms_freq_own"]
    return row


_SHOWN = (
    "quality",
    "taps_ratio",
    "ms_freq_512",
    "ms_freq_own",
    "ms_spatial_512",
    "db_adaptive_vs_non",
    "db_adaptive_vs_ref",
)


def measure_volume(name, version, vol, sp, views, nerr: int, big, quick: bool, noise: dict) -> list[dict]:
    """The table's rows for one volume (own size or padded): one per configuration of CONFIGS."""
    n = max(vol.shape)
    own = (n, n)
    label = f"{name} {'x'.join(map(str, vol.shape[::-1]))}"
    print(f"== {label} ({version}), spacing {sp}", flush=True)
    if not quick:
        common.wait_for_quiet(max_wait=120)
    specs = _prepare_all(vol, sp)
    # warm up every path once
    for s in specs.values():
        fvr.render(s, views[0], big, **CUES)
        fvr.render(s, views[0], own, **CUES)
    fvr.render_spatial(vol, views[0], (8, 8), spacing=sp, **CUES)
    T, st, shaded = _time_views(vol, sp, specs, views, big, own, 1 if quick else 3, noise)
    err = _errors(vol, sp, specs, views[:nerr], big, quick)
    rows = []
    for label_q, _preset, tol in CONFIGS:
        row = _row(label_q, specs[label_q, tol], label, version, sp, own, T, st[label_q], shaded[label_q], err[label_q])
        rows.append(row)
        print({k: row[k] for k in _SHOWN}, flush=True)
    return rows


_WORK_COLS = {
    "data": "data (x*y*z)",
    "version": "size",
    "quality": "preset",
    "filter": "large filter",
    "samples": "samples",
    "large_samples_adaptive": "large-filter samples, adaptive",
    "taps_non_adaptive": "taps, non-adaptive",
    "taps_adaptive": "taps, adaptive",
    "taps_ratio": "ratio",
}
_TIME_COLS = {
    "data": "data",
    "version": "size",
    "quality": "preset",
    "ms_freq_512": "freq 512^2",
    "ms_freq_512_non_adaptive": "freq 512^2 non-adaptive",
    "ms_spatial_512": "spatial 512^2",
    "spatial_over_freq_512": "spatial/freq",
    "own_size": "own size",
    "ms_freq_own": "freq own",
    "ms_spatial_own": "spatial own",
    "spatial_over_freq_own": "spatial/freq",
    "db_adaptive_vs_non": "dB adaptive vs non",
    "db_adaptive_vs_non_shaded": "dB (shaded)",
    "db_adaptive_vs_ref": "dB adaptive vs exact",
    "db_non_adaptive_vs_ref": "dB non-adaptive vs exact",
}


def report(res: dict) -> str:
    """The Markdown of ``table1.md``."""
    noise, big, nviews, nerr, rows = res["noise"], res["size"], res["views"], res["error_views"], res["rows"]
    md = common.header_md("Table 1, reproduced (bench.table1)", res["command"], res["machine"])
    md += (
        f"{nviews} random views (seed 7); times are medians, frequency and spatial domain alternated view by view (a view's "
        f"block repeated, up to 3 times, while other processes used > 20 % of the cores: {noise.get('retries', 0)} retries in "
        f"{noise.get('blocks', 0)} blocks, {noise.get('still_disturbed', 0)} still disturbed); "
        f"shaded and depth cued ({res['cues']}); samples and taps per view at {big[0]}^2 (shaded, so both spectra are "
        f"read at each tap); errors: worst of {nerr} views, plain projection unless marked shaded.  "
        f"Adaptive tolerance: the preset's default (`fast` {ADAPTIVE_DB['fast']:g} dB, the paper's regime with its 3x3x3 "
        f"filter; `balanced` {ADAPTIVE_DB['balanced']:g} dB), and `balanced` at -25 dB.\n\n"
    )
    md += "Filtering work (per view, at 512^2):\n\n"
    md += common.md_table(rows, list(_WORK_COLS), list(_WORK_COLS.values()))
    md += "\nRendering time (ms per view, shaded + depth cued) and error:\n\n"
    md += common.md_table(rows, list(_TIME_COLS), list(_TIME_COLS.values()))
    md += "\nThe paper (IRIS Crimson, 50 MHz R4000, 3x3x3 filter, adaptive, image at the volume's size):\n\n"
    md += common.md_table(
        PAPER,
        ["data", "size", "ops_non_adaptive", "ops_adaptive", "ratio", "freq_s", "spatial_s"],
        ["data", "size", "ops non-adaptive", "ops adaptive", "ratio", "freq s", "spatial s"],
    )
    return md


def main(argv=None):
    args = _parse(argv)
    quick = args.quick
    mach = common.start(quick)
    big = (48, 48) if quick else (512, 512)
    nviews = 1 if quick else args.views
    nerr = 1 if quick else args.error_views
    views = common.random_views(nviews, seed=7)
    rows = []
    noise = {}
    for name, version, vol, sp in volumes(quick):
        rows += measure_volume(name, version, vol, sp, views, nerr, big, quick, noise)
    common.finish(mach)
    res = {
        "machine": mach,
        "command": COMMAND + (" --quick" if quick else ""),
        "size": list(big),
        "views": nviews,
        "error_views": nerr,
        "noise": noise,
        "cues": "1 white light from the right, ambient 0.15, linear depth cue 0.5",
        "rows": rows,
        "paper": PAPER,
    }
    md = report(res)
    common.save_to(args.out, "table1" + ("-quick" if quick else ""), res, md)
    print(md)
    return res


if __name__ == "__main__":
    main()
