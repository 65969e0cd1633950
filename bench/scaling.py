"""Scaling with n: prepare, memory and per-view cost of the frequency domain and the spatial twin.

    python -m bench.scaling [--quick] [--out DIR] [--sizes 64,128,...]

For n in {64, 128, 192, 256, 384, 512}, on two volumes: the MRI head of ../shared/data (256^3,
real) resampled to n^3 with ``scipy.ndimage.zoom`` (order 1), and the CT-like phantom
``fvr_numba.testing.phantoms.ct_box`` generated at n^3:

* ``prepare`` seconds (``balanced``, no shading) and its peak memory: the peak RSS (VmHWM,
  restarted before ``prepare``; see ``common.peak_rss_bytes``) of a fresh subprocess that loads
  the volume from an .npy file and prepares it, minus its RSS before ``prepare``;
* stored bytes per voxel;
* ms per view (median of 3 views x 3) at output n x n and at a fixed 512 x 512 (pixel = 1
  voxel), and at 512 x 512 spanning the whole volume (pixel = diagonal / 512), for
  ``fvr.render`` and ``fvr.render_spatial`` (alternated per view; the spatial twin only while
  one view is predicted to take <= 60 s);
* fitted exponents of the log-log slopes (least squares over all n, and over n >= 192).  The
  paper's claim: O(n^2 log n) per view in the frequency domain against O(n^3) in the spatial
  domain; at a fixed output size the frequency domain's cost should barely move with n.

Writes scaling.json, scaling.md and the log-log plot scaling.png (matplotlib, a bench-only
dependency) into the output folder; the full run also copies the plot to bench/scaling.png.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

import fvr_numba as fvr
from bench import common

COMMAND = "python -m bench.scaling"
SIZES = (64, 128, 192, 256, 384, 512)
SPATIAL_LIMIT_S = 60.0

_PREP_CHILD = r"""
import json, gc
import numpy as np, time
from bench import common
import fvr_numba as fvr
fvr.prepare(np.ones((8, 8, 8), np.float32))  # load the cached kernels first
vol = np.load({path!r})
gc.collect()
reset = common.reset_peak_rss()
rss0 = common.rss_bytes(); peak0 = common.peak_rss_bytes()
t = time.perf_counter()
spec = fvr.prepare(vol, quality="balanced")
dt = time.perf_counter() - t
print(json.dumps(dict(seconds=dt, peak_rss=common.peak_rss_bytes(), rss_before=rss0, peak_before=peak0, reset=reset,
                      nbytes=spec.nbytes, padded=list(spec.padded))))
"""


def make_volume(kind: str, n: int, mri) -> np.ndarray:
    if kind == "mri":
        import scipy.ndimage as ndi

        z = n / mri.shape[0]
        v = mri if n == mri.shape[0] else ndi.zoom(mri, z, order=1)
        return np.ascontiguousarray(v[:n, :n, :n], dtype=np.float32)
    from fvr_numba.testing import phantoms

    return (phantoms.ct_box((n, n, n)) + 1000.0).astype(np.float32)


def fit(ns, ys, nmin=0):
    pts = [(n, y) for n, y in zip(ns, ys) if y is not None and n >= nmin]
    if len(pts) < 2:
        return None
    x = np.log([p[0] for p in pts])
    y = np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def plot(res, path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed (pip install matplotlib): no plot", flush=True)
        return False
    colors = {
        "freq_own": "tab:blue",
        "freq_512": "tab:cyan",
        "freq_whole": "tab:purple",
        "spatial_own": "tab:red",
        "spatial_512": "tab:orange",
        "spatial_whole": "tab:brown",
    }
    labels = {
        "freq_own": "fvr.render",
        "freq_512": "fvr.render, pixel 1",
        "freq_whole": "fvr.render, whole volume",
        "spatial_own": "render_spatial",
        "spatial_512": "render_spatial, pixel 1",
        "spatial_whole": "render_spatial, whole volume",
    }
    styles = (("mri", "-", "o"), ("phantom", "--", "s"))
    ns = np.array(sorted({r["n"] for r in res["rows"]}), dtype=float)

    def series(ax, keys):
        for kind, ls, mk in styles:
            rows = [r for r in res["rows"] if r["volume"] == kind]
            for key in keys:
                pts = [(r["n"], r[f"ms_{key}"]) for r in rows if r.get(f"ms_{key}") is not None]
                if not pts:
                    continue
                e = res["exponents"][kind].get(f"ms_{key}")
                ax.plot(
                    *zip(*pts),
                    ls,
                    marker=mk,
                    color=colors[key],
                    ms=4,
                    label=f"{labels[key]} ({kind}): n^{e:.2f}" if e is not None else f"{labels[key]} ({kind})",
                )

    def refs(ax, key_f, key_s):
        r0 = [r for r in res["rows"] if r.get(f"ms_{key_f}")]
        if r0 and len(ns):
            ax.plot(
                ns,
                r0[0][f"ms_{key_f}"] * (ns / r0[0]["n"]) ** 2 * np.log(ns) / np.log(r0[0]["n"]),
                ":",
                color="grey",
                label="n^2 log n",
            )
        s0 = [r for r in res["rows"] if r.get(f"ms_{key_s}")]
        if s0 and len(ns):
            ax.plot(ns, s0[0][f"ms_{key_s}"] * (ns / s0[0]["n"]) ** 3, "-.", color="grey", label="n^3")

    fig, axes = plt.subplots(1, 3, figsize=(17, 5.5))
    series(axes[0], ["freq_own", "spatial_own"])
    refs(axes[0], "freq_own", "spatial_own")
    axes[0].set_title("ms per view, output n x n (pixel = 1 voxel)")
    series(axes[1], ["freq_512", "freq_whole", "spatial_512", "spatial_whole"])
    axes[1].set_title("ms per view, output 512 x 512")
    ax = axes[2]
    for kind, ls, mk in styles:
        rows = [r for r in res["rows"] if r["volume"] == kind]
        if not rows:
            continue
        e = res["exponents"][kind]
        ns_k = [r["n"] for r in rows]
        ax.plot(
            ns_k,
            [r["prepare_s"] for r in rows],
            ls,
            marker=mk,
            color="tab:green",
            label=f"prepare s ({kind}): n^{e['prepare_s']:.2f}" if e.get("prepare_s") is not None else "prepare s",
        )
        ax.plot(
            ns_k,
            [r["prepare_peak_increase_GB"] for r in rows],
            ls,
            marker=mk,
            color="tab:purple",
            label=f"prepare peak memory GB ({kind}): n^{e['prepare_peak_increase_GB']:.2f}"
            if e.get("prepare_peak_increase_GB") is not None
            else "peak GB",
        )
        ax.plot(
            ns_k,
            [r["bytes_per_voxel"] * r["n"] ** 3 / 1e9 for r in rows],
            ls,
            marker=mk,
            color="tab:olive",
            label=f"stored spectrum GB ({kind})",
        )
    ax.set_title("prepare (balanced, no shading)")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("n (volume n^3)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("ms per view (median)")
    fig.suptitle(
        f"fvr-numba scaling, exponents fitted over all n ({res['machine']['cpu']}, {res['machine']['cores']} cores, "
        f"commit {res['machine']['commit']})",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


#: the quantities whose log-log slopes are fitted, in the order of the exponents' table
FIT_KEYS = (
    "prepare_s",
    "prepare_peak_increase_GB",
    "ms_freq_own",
    "ms_freq_512",
    "ms_freq_whole",
    "ms_spatial_own",
    "ms_spatial_512",
    "ms_spatial_whole",
)


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(ap)
    ap.add_argument("--sizes", default=None, help="comma-separated n (default 64,128,192,256,384,512)")
    ap.add_argument("--views", type=int, default=3)
    return ap.parse_args(argv)


def _time_cases(vol, spec, views, cases: dict, spatial_ok: dict, tries: int, noise: dict):
    """Seconds per view of the frequency domain (``tf``) and the spatial twin (``ts``, while
    ``spatial_ok``), alternated per view, and the FFT grids of the last view, by case."""
    tf = {k: [] for k in cases}
    ts = {k: [] for k in cases}
    shapes = {}

    def block(v):
        f_, s_, sh_ = {k: [] for k in cases}, {k: [] for k in cases}, {}
        for key, (size, p) in cases.items():
            for _ in range(3):
                t = time.perf_counter()
                _, st = fvr.Renderer(spec, size, pixel_size=p).render_with_stats(v)
                f_[key].append(time.perf_counter() - t)
            sh_[key] = st["fft_shape"]
            if spatial_ok[key]:
                t = time.perf_counter()
                fvr.render_spatial(vol, v, size, pixel_size=p)
                s_[key].append(time.perf_counter() - t)
        return f_, s_, sh_

    for v in views:
        f_, s_, shapes = common.clean(lambda: block(v), tries=tries, stats=noise)
        for key in cases:
            tf[key] += f_[key]
            ts[key] += s_[key]
            if s_[key] and s_[key][-1] > SPATIAL_LIMIT_S:
                spatial_ok[key] = False
    return tf, ts, shapes


def _row(kind: str, n: int, child: dict, vol, spec, tf: dict, ts: dict, shapes: dict, pw: float) -> dict:
    """One row of the table: volume ``kind`` at ``n``."""

    def name(k):
        return "512" if k == "fixed" else k

    row = dict(
        volume=kind,
        n=n,
        padded=child["padded"],
        prepare_s=child["seconds"],
        prepare_peak_rss_GB=child["peak_rss"] / 1e9,
        prepare_rss_before_GB=child["rss_before"] / 1e9,
        prepare_peak_increase_GB=(child["peak_rss"] - child["rss_before"]) / 1e9,
        volume_GB=vol.nbytes / 1e9,
        bytes_per_voxel=spec.bytes_per_voxel,
        ms_freq_own=common.med_ms(tf["own"]),
        ms_freq_512=common.med_ms(tf["fixed"]),
        ms_freq_whole=common.med_ms(tf["whole"]),
        ms_spatial_own=common.med_ms(ts["own"]) if ts["own"] else None,
        ms_spatial_512=common.med_ms(ts["fixed"]) if ts["fixed"] else None,
        ms_spatial_whole=common.med_ms(ts["whole"]) if ts["whole"] else None,
        **{f"min_ms_freq_{name(k)}": float(np.min(tf[k]) * 1e3) for k in tf},
        **{f"min_ms_spatial_{name(k)}": (float(np.min(ts[k]) * 1e3) if ts[k] else None) for k in ts},
        whole_pixel=pw,
        fft_own=str(shapes["own"]),
        fft_512=str(shapes["fixed"]),
        fft_whole=str(shapes["whole"]),
    )
    for k in ("own", "fixed", "whole"):
        if ts[k]:
            row[f"spatial_over_freq_{name(k)}"] = row[f"ms_spatial_{name(k)}"] / row[f"ms_freq_{name(k)}"]
    return row


def measure_size(kind: str, n: int, mri, tmp: Path, views, fixed, spatial_ok: dict, prev: dict, quick: bool, noise):
    """One volume at one n: ``prepare`` in a fresh subprocess (seconds, peak memory), then the
    per-view costs.  Returns the row and what the next n predicts the spatial twin's time from;
    ``spatial_ok`` is updated in place."""
    if not quick:
        common.wait_for_quiet(max_wait=120)
    vol = make_volume(kind, n, mri)
    f = tmp / f"{kind}{n}.npy"
    np.save(f, vol)
    child = common.run_fresh(_PREP_CHILD.format(path=str(f)))
    f.unlink()
    spec = fvr.prepare(vol, quality="balanced")
    own = (n, n)
    # "whole": the fixed 512^2 image spans the volume's diagonal (pixel = diag / 512)
    pw = float(np.linalg.norm(vol.shape)) / fixed[0]
    cases = {"own": (own, 1.0), "fixed": (fixed, 1.0), "whole": (fixed, pw)}
    for size, p in cases.values():
        fvr.render(spec, views[0], size, pixel_size=p)
    # predict the spatial twin's time from the previous n (it grows at most as n^3)
    for key in cases:
        if key in prev and prev[key] * (n / prev["n"]) ** 3 > SPATIAL_LIMIT_S:
            spatial_ok[key] = False
    tf, ts, shapes = _time_cases(vol, spec, views, cases, spatial_ok, 1 if quick else 3, noise)
    row = _row(kind, n, child, vol, spec, tf, ts, shapes, pw)
    print({k: (round(x, 3) if isinstance(x, float) else x) for k, x in row.items()}, flush=True)
    return row, {"n": n, **{k: (np.median(ts[k]) if ts[k] else np.inf) for k in cases}}


def measure(kinds, sizes, mri, views, fixed, quick: bool, noise: dict) -> list[dict]:
    """The rows of every volume kind at every n (the .npy files of the subprocesses in a
    temporary folder, removed after)."""
    w = make_volume("phantom", 12, None)
    fvr.render_spatial(w, views[0], (8, 8))  # compile / load the spatial kernels before timing
    fvr.render(fvr.prepare(w), views[0], (8, 8))
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="fvr-scaling-"))
    try:
        for kind in kinds:
            spatial_ok = {"own": True, "fixed": True, "whole": True}
            prev = {}
            for n in sizes:
                row, prev = measure_size(kind, n, mri, tmp, views, fixed, spatial_ok, prev, quick, noise)
                rows.append(row)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows


def exponents(rows, kinds, quick: bool) -> dict:
    """The fitted log-log slopes per volume kind: over all n, over the large n, and on the best
    sample per n."""
    exps = {}
    big_n = 192 if not quick else 16
    for kind in kinds:
        rs = [r for r in rows if r["volume"] == kind]
        ns = [r["n"] for r in rs]
        exps[kind] = {k: fit(ns, [r[k] for r in rs]) for k in FIT_KEYS}
        exps[kind + f" (n>={big_n})"] = {k: fit(ns, [r[k] for r in rs], big_n) for k in FIT_KEYS}
        # the same fits on the best of the samples (timeit's statistic): less sensitive to bursts
        # of load from other users of the machine than the median of a few views
        exps[kind + " (best of N)"] = {k: fit(ns, [r.get("min_" + k, r[k]) for r in rs]) for k in FIT_KEYS}
    return exps


_ROW_COLS = {
    "volume": "volume",
    "n": "n",
    "prepare_s": "prepare s",
    "prepare_peak_increase_GB": "prepare peak GB",
    "bytes_per_voxel": "bytes/voxel",
    "ms_freq_own": "freq ms, n^2",
    "ms_spatial_own": "spatial ms, n^2",
    "spatial_over_freq_own": "spatial/freq",
    "ms_freq_512": "freq ms, 512^2",
    "ms_spatial_512": "spatial ms, 512^2",
    "spatial_over_freq_512": "spatial/freq",
    "fft_512": "FFT grid at 512^2",
    "ms_freq_whole": "freq ms, 512^2 whole",
    "ms_spatial_whole": "spatial ms, 512^2 whole",
    "spatial_over_freq_whole": "spatial/freq",
}
_FIT_HEADS = [
    "volume (points)",
    "prepare s",
    "prepare peak",
    "freq n^2",
    "freq 512^2",
    "freq 512^2 whole",
    "spatial n^2",
    "spatial 512^2",
    "spatial 512^2 whole",
]


def report(res: dict, shown: str | None) -> str:
    """The Markdown of ``scaling.md`` (``shown``: where the plot is, None without one)."""
    noise, nviews = res["noise"], res["views"]
    md = common.header_md("Scaling with n (bench.scaling)", res["command"], res["machine"])
    md += (
        "balanced, no shading; pixel = 1 voxel, except at 512^2 whole, where the 512^2 image spans the volume's "
        "diagonal (pixel = diag/512 voxels, so the image always shows the whole volume); "
        f"ms = median over {nviews} views (x3 for the frequency domain), "
        f"frequency and spatial alternated per view; "
        f"a view's block is repeated (up to 3 times) while other processes use > 20 % of the cores "
        f"({noise.get('retries', 0)} retries in {noise.get('blocks', 0)} blocks, "
        f"{noise.get('still_disturbed', 0)} still disturbed).  Peak memory: peak RSS (VmHWM) of a fresh subprocess minus its "
        f"RSS before `prepare` (the volume itself, loaded before, is not counted).\n\n"
    )
    md += common.md_table(res["rows"], list(_ROW_COLS), list(_ROW_COLS.values()))
    md += (
        "\nFitted exponents (log-log least squares; cost ~ n^e; on the medians, and on the best sample per n, "
        "which bursts of other load on this shared machine disturb less):\n\n"
    )
    erows = [
        dict(fit=k, **{kk: (None if v is None else round(v, 2)) for kk, v in e.items()})
        for k, e in res["exponents"].items()
    ]
    md += common.md_table(erows, ["fit", *FIT_KEYS], _FIT_HEADS)
    md += (
        "\nReference slopes: n^2 log n has a local exponent 2 + 1/ln n (2.19 at n = 200); n^3 is 3; a constant is 0.  "
        "At a fixed 512^2 output and pixel = 1 voxel the FFT grid follows the volume's projected extent (plus a "
        "margin for the tails), not the image: a window around the footprint is computed and the rest of the image "
        "is zero, so the cost grows with n even at a fixed output; beyond n ~ 290 the extent exceeds 512 and the grid "
        "is larger than the image.\n"
    )
    if shown:
        md += f"\nPlot: `{shown}`.\n"
    return md


def main(argv=None):
    args = _parse(argv)
    quick = args.quick
    mach = common.start(quick)
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else ([12, 16, 24] if quick else list(SIZES))
    fixed = (32, 32) if quick else (512, 512)
    nviews = 1 if quick else args.views
    views = common.random_views(nviews, seed=11)
    mri = None if quick else common.load_mri()
    kinds = ["phantom"] if quick or mri is None else ["mri", "phantom"]
    noise = {}
    rows = measure(kinds, sizes, mri, views, fixed, quick, noise)
    exps = exponents(rows, kinds, quick)
    common.finish(mach)
    res = {
        "machine": mach,
        "command": COMMAND + (" --quick" if quick else ""),
        "sizes": sizes,
        "fixed_size": list(fixed),
        "views": nviews,
        "rows": rows,
        "exponents": exps,
        "noise": noise,
        "volumes": {
            "mri": "MRI head 256^3 (../shared/data) resampled with scipy.ndimage.zoom(order=1)",
            "phantom": "fvr_numba.testing.phantoms.ct_box(n^3) + 1000 (air 0, tissue, bone shell, noise)",
        },
    }
    out = common.out_dir(args.out)
    png = out / ("scaling-quick.png" if quick else "scaling.png")
    res["plot"] = str(png) if plot(res, png) else None
    if res["plot"] and not quick and args.out is None:
        shutil.copy(png, common.ROOT / "bench" / "scaling.png")
    shown = None
    if res["plot"]:
        shown = "bench/scaling.png" if (not quick and args.out is None) else str(png)
    md = report(res, shown)
    common.save_to(args.out, "scaling" + ("-quick" if quick else ""), res, md)
    print(md)
    return res


if __name__ == "__main__":
    main()
