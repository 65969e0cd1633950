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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(ap)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--error-views", type=int, default=2)
    args = ap.parse_args(argv)
    quick = args.quick
    mach = common.start(quick)
    big = (48, 48) if quick else (512, 512)
    nviews = 1 if quick else args.views
    nerr = 1 if quick else args.error_views
    views = common.random_views(nviews, seed=7)
    rows = []
    noise = {}
    for name, version, vol, sp in volumes(quick):
        n = max(vol.shape)
        own = (n, n)
        label = f"{name} {'x'.join(map(str, vol.shape[::-1]))}"
        print(f"== {label} ({version}), spacing {sp}", flush=True)
        if not quick:
            common.wait_for_quiet(max_wait=120)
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
        preset = {c[0]: c[1] for c in CONFIGS}
        tol = {c[0]: c[2] for c in CONFIGS}
        # warm up every path once
        for s in specs.values():
            fvr.render(s, views[0], big, **CUES)
            fvr.render(s, views[0], own, **CUES)
        fvr.render_spatial(vol, views[0], (8, 8), spacing=sp, **CUES)

        # ------------------------------------------------ timing: all of it per view, alternated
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
            T_, out = common.clean(lambda: block(v), tries=1 if quick else 3, stats=noise)
            for k in T:
                T[k] += T_[k]
            for q in preset:
                sa, sna, d = out[q]
                st[q]["a"].append(sa)
                st[q]["na"].append(sna)
                shaded_ad_vs_na[q].append(d)

        # ------------------------------------------------ errors of the plain projection
        err = {q: {"a_vs_na": [], "a_vs_ref": [], "na_vs_ref": []} for q in preset}
        for v in views[:nerr]:
            t = time.perf_counter()
            ref = reference_projection(vol, v.matrix, big, method="direct" if quick else "finufft", spacing=sp)
            print(f"  reference {time.perf_counter() - t:.0f} s", flush=True)
            for q in preset:
                a = fvr.render(specs[q, tol[q]], v, big)
                na = fvr.render(specs[preset[q], None], v, big)
                err[q]["a_vs_na"].append(db(a, na))
                err[q]["a_vs_ref"].append(db(a, ref))
                err[q]["na_vs_ref"].append(db(na, ref))

        for q in preset:
            sa, sna = st[q]["a"], st[q]["na"]
            taps_a = float(np.mean([s["taps"] for s in sa]))
            taps_na = float(np.mean([s["taps"] for s in sna]))
            row = dict(
                data=label,
                version=version,
                spacing="x".join(f"{x:g}" for x in sp[::-1]),
                quality=q,
                filter=f"{specs[q, tol[q]].filter.width}^3",
                padded="x".join(map(str, specs[q, tol[q]].padded[::-1])),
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
                db_adaptive_vs_non=float(np.max(err[q]["a_vs_na"])),
                db_adaptive_vs_non_shaded=float(np.max(shaded_ad_vs_na[q])),
                db_adaptive_vs_ref=float(np.max(err[q]["a_vs_ref"])),
                db_non_adaptive_vs_ref=float(np.max(err[q]["na_vs_ref"])),
                adaptive_db=specs[q, tol[q]].adaptive_db,
            )
            row["spatial_over_freq_512"] = row["ms_spatial_512"] / row["ms_freq_512"]
            row["spatial_over_freq_own"] = row["ms_spatial_own"] / row["ms_freq_own"]
            rows.append(row)
            print(
                {
                    k: row[k]
                    for k in (
                        "quality",
                        "taps_ratio",
                        "ms_freq_512",
                        "ms_freq_own",
                        "ms_spatial_512",
                        "db_adaptive_vs_non",
                        "db_adaptive_vs_ref",
                    )
                },
                flush=True,
            )
        specs = None  # free them (the closures above are done with them)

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
    md = common.header_md("Table 1, reproduced (bench.table1)", res["command"], mach)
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
    md += common.md_table(
        rows,
        [
            "data",
            "version",
            "quality",
            "filter",
            "samples",
            "large_samples_adaptive",
            "taps_non_adaptive",
            "taps_adaptive",
            "taps_ratio",
        ],
        [
            "data (x*y*z)",
            "size",
            "preset",
            "large filter",
            "samples",
            "large-filter samples, adaptive",
            "taps, non-adaptive",
            "taps, adaptive",
            "ratio",
        ],
    )
    md += "\nRendering time (ms per view, shaded + depth cued) and error:\n\n"
    md += common.md_table(
        rows,
        [
            "data",
            "version",
            "quality",
            "ms_freq_512",
            "ms_freq_512_non_adaptive",
            "ms_spatial_512",
            "spatial_over_freq_512",
            "own_size",
            "ms_freq_own",
            "ms_spatial_own",
            "spatial_over_freq_own",
            "db_adaptive_vs_non",
            "db_adaptive_vs_non_shaded",
            "db_adaptive_vs_ref",
            "db_non_adaptive_vs_ref",
        ],
        [
            "data",
            "size",
            "preset",
            "freq 512^2",
            "freq 512^2 non-adaptive",
            "spatial 512^2",
            "spatial/freq",
            "own size",
            "freq own",
            "spatial own",
            "spatial/freq",
            "dB adaptive vs non",
            "dB (shaded)",
            "dB adaptive vs exact",
            "dB non-adaptive vs exact",
        ],
    )
    md += "\nThe paper (IRIS Crimson, 50 MHz R4000, 3x3x3 filter, adaptive, image at the volume's size):\n\n"
    md += common.md_table(
        PAPER,
        ["data", "size", "ops_non_adaptive", "ops_adaptive", "ratio", "freq_s", "spatial_s"],
        ["data", "size", "ops non-adaptive", "ops adaptive", "ratio", "freq s", "spatial s"],
    )
    common.save_to(args.out, "table1" + ("-quick" if quick else ""), res, md)
    print(md)
    return res


if __name__ == "__main__":
    main()
