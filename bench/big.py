"""Big volumes (issue 14): streaming ``prepare`` against one in-memory rfftn, peak memory, the
cost model, and views of the prepared spectra.

    python -m bench.big [--quick] [--out DIR] [--sizes 256,600,1024] [--rounds 2]

Volumes: the CThead (256 x 256 x 113 uint16, ../shared/data) resampled by trilinear
interpolation (the same as ``scipy.ndimage.zoom(order=1)``, grid_mode False; done slab by slab)
to 256^3 int16, 600 x 512 x 512 int16 and 1024^3 uint16, cached as .npy under
bench/out/big-data/ and opened with ``mmap_mode="r"``.  ``--quick`` runs the same code on a
CThead-like phantom of 24 x 26 x 28 and 40 x 36 x 32 (the smoke test).

Per size, alternating in fresh subprocesses (A, B, A, B ...), so the ratio sees the same load:

* A: ``prepare`` of the memory-mapped volume (``balanced``, no shading; with ``path=`` for 1024^3
  and, as a second row, for 600 x 512 x 512), its seconds and peak RSS (VmHWM of the fresh
  process: the interpreter, numpy/scipy/numba and the cached kernels (~0.2 GB), the input's
  pages while a slab is read (released after each slab), the slab buffers, the in-RAM
  intermediates and the in-RAM spectrum; the page cache of the temp and spectrum files is not
  part of it);
* B: ``scipy.fft.rfftn`` of the padded float32 grid (the volume embedded, workers=2), its
  seconds (the output's first touch included, as in A).

Then views of a shading spectrum (``shading=True``, ``path=`` for the largest) with fvr.render:
plain, preview, 3 lights + depth cue, at 800 x 800 with the volume fitted and at one pixel per
voxel (the default size), ms (median of 3 after a warm-up) and where the time goes
(``stats``: samples, taps, the inverse FFT's grid).  ``fvr_numba.preparation.estimate`` is
printed beside every measurement.

``--materials`` (issue 22) adds, per size, the 3-channel prepare of the same volume in Hounsfield
units (``units="hu", materials="auto"``, in RAM and with ``path=``): the CThead calibrated to HU
first (:func:`fvr_numba.drr.calibrate_hu`, its own air and soft-tissue peaks), then resampled
the same way to int16 HU (cached as ``cthead_hu_*.npy``; ``--quick``: :func:`ct_box`'s HU);
its rows say ``channels 3`` and are predicted by ``estimate(..., channels=3)``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from bench import common

COMMAND = "python -m bench.big"

SIZES = {
    "256": ((256, 256, 256), "int16"),
    "600": ((600, 512, 512), "int16"),
    "1024": ((1024, 1024, 1024), "uint16"),
}
QUICK = {"q1": ((24, 26, 28), "int16"), "q2": ((40, 36, 32), "uint16")}


# ----------------------------------------------------------------------------- data
def _axis_weights(n_in: int, n_out: int):
    """Linear interpolation along one axis as scipy.ndimage.zoom(order=1) does it (grid_mode
    False): output i samples input i * (n_in - 1) / (n_out - 1); returns (i0, i1, w1)."""
    if n_out == 1:
        x = np.zeros(1)
    else:
        x = np.arange(n_out, dtype=np.float64) * ((n_in - 1) / (n_out - 1))
    i0 = np.clip(np.floor(x).astype(np.int64), 0, n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, x - i0


def resample_linear(vol: np.ndarray, shape, dtype, path: Path, planes: int = 16) -> Path:
    """Trilinear resampling of ``vol`` to ``shape`` written slab by slab into the .npy ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=tuple(shape))
    (z0_, z1_, wz), (y0_, y1_, wy), (x0_, x1_, wx) = [_axis_weights(a, b) for a, b in zip(vol.shape, shape)]
    v = vol.astype(np.float64)
    # y and x first, per input plane (the input is small), then z per output slab
    vy = v[:, y0_] * (1 - wy)[None, :, None] + v[:, y1_] * wy[None, :, None]
    vyx = vy[:, :, x0_] * (1 - wx)[None, None, :] + vy[:, :, x1_] * wx[None, None, :]
    integer = np.issubdtype(np.dtype(dtype), np.integer)
    for s0 in range(0, shape[0], planes):
        s1 = min(shape[0], s0 + planes)
        w = wz[s0:s1][:, None, None]
        slab = vyx[z0_[s0:s1]] * (1 - w) + vyx[z1_[s0:s1]] * w
        if integer:
            slab = np.clip(np.rint(slab), np.iinfo(dtype).min, np.iinfo(dtype).max)
        out[s0:s1] = slab.astype(dtype)
    out.flush()
    del out
    os.replace(tmp, path)
    return path


def volume_path(key: str, quick: bool, out: Path, hu: bool = False) -> Path:
    """The cached .npy of size ``key`` (``hu``: in Hounsfield units, int16, for ``--materials``)."""
    shape, dtype = (QUICK if quick else SIZES)[key]
    if hu:
        dtype = "int16"
    d = out / "big-data"
    p = d / f"cthead{'_hu' if hu else ''}_{shape[0]}x{shape[1]}x{shape[2]}_{dtype}.npy"
    if p.exists():
        return p
    if quick:
        sys.path.insert(0, str(common.ROOT))
        from fvr_numba.testing import phantoms

        src = phantoms.ct_box((20, 22, 18), seed=3) + (0.0 if hu else 1000.0)
    else:
        src = common.load_cthead()
        if src is None:
            raise SystemExit("CThead not found in ../shared/data")
        if hu:
            from fvr_numba import drr

            src = drr.calibrate_hu(src)[0]
    print(f"resampling the CThead to {shape} {dtype} -> {p}", flush=True)
    return resample_linear(src, shape, dtype, p)


# ----------------------------------------------------------------------------- children
_PREP = r"""
import json, sys, time, os
import numpy as np
from bench import common
import fvr_numba as fvr
from fvr_numba import preparation as P
for dt in (np.int16, np.uint16):                # load the cached kernels first (read-only input)
    w = np.ones((8, 8, 8), dt); w.flags.writeable = False
    fvr.prepare(w)
import gc; gc.collect()
vol = np.load({path!r}, mmap_mode="r")
out = {out!r}
common.reset_peak_rss()
rss0 = common.rss_bytes()
t = time.perf_counter()
spec = fvr.prepare(vol, quality="balanced", shading={shading}, path=out, **{kw!r})
dt = time.perf_counter() - t
peak = common.peak_rss_bytes()
print(json.dumps(dict(seconds=dt, peak_rss=peak, rss_before=rss0, info=spec.info.get("prepare"),
                      padded=list(spec.padded), spectrum_bytes=spec.nbytes, bytes_per_voxel=spec.bytes_per_voxel,
                      file_bytes=(os.path.getsize(out) if out else None))))
"""

_FFT = r"""
import json, time
import numpy as np, scipy.fft as sfft
from fvr_numba import preparation as P
vol = np.load({path!r}, mmap_mode="r")
N = P.padded_shape(vol.shape, "balanced")
buf = np.zeros(N, np.float32)
nz, ny, nx = vol.shape
for z0 in range(0, nz, 32):
    buf[z0:min(nz, z0 + 32), :ny, :nx] = vol[z0:z0 + 32]
sfft.rfftn(np.zeros((8, 8, 8), np.float32), workers=2)
t = time.perf_counter()
G = sfft.rfftn(buf, workers=2, overwrite_x=True)
dt = time.perf_counter() - t
print(json.dumps(dict(seconds=dt, padded=list(N))))
"""

_VIEWS = r"""
import json, time
import numpy as np
import fvr_numba as fvr
spec = fvr.Spectrum.load({spath!r}, mmap=True, verify=False) if {spath!r} else None
if spec is None:
    vol = np.load({path!r}, mmap_mode="r")
    spec = fvr.prepare(vol, quality="balanced", shading=True)
LIGHTS = [fvr.Light(direction=(1.0, 0.0, 0.0), color=(1.0, 0.15, 0.15)),
          fvr.Light(direction=(-0.5, 0.866, 0.0), color=(0.15, 1.0, 0.15)),
          fvr.Light(direction=(-0.5, -0.866, 0.0), color=(0.15, 0.15, 1.0))]
view = fvr.View(30.0, 20.0, 0.0)
d = fvr.default_size(spec.shape)
fit = max(d) / 800.0
rows = []
for size_name, size, p in (("800^2 fit", (800, 800), fit), ("1 px per voxel", d, 1.0)):
    for name, kw in (("plain", {{}}), ("preview", dict(preview=True)),
                     ("3 lights + depth cue", dict(lights=LIGHTS, ambient=0.15, depth_cue=0.5))):
        t = time.perf_counter()
        img, st = fvr.Renderer(spec, size, pixel_size=p, **kw).render_with_stats(view)
        first = time.perf_counter() - t
        ts = []
        for _ in range({reps}):
            t = time.perf_counter()
            fvr.render(spec, view, size, pixel_size=p, **kw)
            ts.append(time.perf_counter() - t)
        rows.append(dict(size=size_name, shape=list(img.shape[:2]), pixel_size=p, view=name, ms=float(np.median(ts) * 1e3),
                         first_ms=first * 1e3, fft_shape=list(st["fft_shape"]), samples=st["large_samples"] + st["small_samples"],
                         taps=st["taps"], finite=bool(np.isfinite(img).all())))
print(json.dumps(dict(rows=rows, spectrum_bytes=spec.nbytes)))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_args(ap)
    ap.add_argument("--sizes", default=None, help="comma-separated keys of " + ",".join(SIZES))
    ap.add_argument("--rounds", type=int, default=2, help="A/B rounds per size (fresh processes)")
    ap.add_argument("--no-views", action="store_true")
    ap.add_argument(
        "--materials",
        action="store_true",
        help="also the 3-channel prepare (units='hu', materials='auto') of the HU volume",
    )
    args = ap.parse_args(argv)
    quick = args.quick
    out = common.out_dir(args.out)
    keys = list(QUICK) if quick else (args.sizes.split(",") if args.sizes else list(SIZES))
    rounds = 1 if quick else args.rounds
    mach = common.machine_now()
    from fvr_numba import preparation as P

    res = {"machine": mach, "command": COMMAND + (" --quick" if quick else ""), "rows": [], "views": []}
    for key in keys:
        shape, dtype = (QUICK if quick else SIZES)[key]
        path = volume_path(key, quick, out)
        modes = [None] if key in ("256", "q1") else ([None, "file"] if key in ("600", "q2") else ["file"])
        kinds = [False] + ([True] if args.materials and key != "1024" else [])
        for mode, hu in [(m, h) for h in kinds for m in (modes if not h else [None, "file"])]:
            vpath = volume_path(key, quick, out, hu=True) if hu else path
            kw = dict(units="hu", materials="auto") if hu else {}
            channels = 3 if hu else 1
            spath = str(out / f"big-{key}.fvr") if mode == "file" else None
            est = P.estimate(
                shape, quality="balanced", path=bool(spath), input_dtype="int16" if hu else dtype, channels=channels
            )
            prep, fft = [], []
            # (1024^3: no in-memory rfftn, its 1280^3 grid and transform would take 17 GB)
            with_fft = key != "1024"
            for _ in range(rounds if with_fft else 1):
                code = _PREP.format(path=str(vpath), out=spath, shading=False, kw=kw)
                prep.append(common.run_fresh(code, timeout=3600))
                if with_fft:
                    fft.append(common.run_fresh(_FFT.format(path=str(path)), timeout=3600))
                print(key, mode, json.dumps(prep[-1]), json.dumps(fft[-1] if fft else None), flush=True)
            ps = float(np.median([p["seconds"] for p in prep]))
            fs = float(np.median([f["seconds"] for f in fft])) if fft else float("nan")
            peak = max(p["peak_rss"] for p in prep)
            row = {
                "key": key,
                "shape": list(shape),
                "dtype": "int16 HU" if hu else dtype,
                "channels": channels,
                "out": "file" if spath else "RAM",
                "padded": prep[0]["padded"],
                "prepare_s": ps,
                "prepare_runs": [p["seconds"] for p in prep],
                "rfftn_s": fs,
                "rfftn_runs": [f["seconds"] for f in fft],
                "ratio": ps / fs,
                "peak_rss": peak,
                "rss_before": prep[0]["rss_before"],
                "passes": prep[0]["info"]["pass_seconds"],
                "bytes_per_voxel": prep[0]["bytes_per_voxel"],
                "file_bytes": prep[0]["file_bytes"],
                "est_peak": est["peak_bytes"],
                "est_s": est["seconds"],
                "est_file_bytes": est["file_bytes"],
                "est_spectrum_bpv": est["spectrum_bytes_per_voxel"],
            }
            res["rows"].append(row)
        if not args.no_views:
            big = key in ("1024",)
            spath = None
            if big:
                spath = str(out / f"big-{key}-shading.fvr")
                if not os.path.exists(spath):
                    r = common.run_fresh(_PREP.format(path=str(path), out=spath, shading=True), timeout=3600)
                    res.setdefault("shading_prepare", {})[key] = r
            v = common.run_fresh(_VIEWS.format(path=str(path), spath=spath, reps=1 if quick else 3), timeout=3600)
            for row in v["rows"]:
                row["key"] = key
            res["views"].extend(v["rows"])
            print(json.dumps(v["rows"]), flush=True)
        for f in (out / f"big-{key}.fvr",):
            if f.exists():
                f.unlink()
    common.finish(mach)
    md = _markdown(res)
    name = "big-quick" if quick else "big"
    common.save_to(out, name, res, md)
    print(md)
    return res


def _markdown(res) -> str:
    m = res["machine"]
    s = common.header_md("Big volumes: streaming prepare (bench.big)", res["command"], m)
    s += (
        "Volumes: the CThead resampled (trilinear, slab-wise) and memory-mapped; `balanced`, no shading; "
        "fresh processes alternated (prepare, rfftn, prepare, rfftn). Peak RSS: VmHWM of the fresh "
        "process (interpreter and libraries ~0.2 GB included; page cache of temp/spectrum files not).\n\n"
    )
    rows = []
    for r in res["rows"]:
        rows.append(
            {
                "volume": "x".join(map(str, r["shape"])) + " " + r["dtype"],
                "channels": r.get("channels", 1),
                "spectrum": r["out"],
                "padded": "x".join(map(str, r["padded"])),
                "prepare s": r["prepare_s"],
                "rfftn s": r["rfftn_s"],
                "ratio": r["ratio"],
                "peak RSS GB": r["peak_rss"] / 1e9,
                "predicted s": r["est_s"],
                "predicted peak GB": (r["est_peak"] + r["rss_before"]) / 1e9,
                "B/voxel": r["bytes_per_voxel"],
            }
        )
    s += common.md_table(rows, list(rows[0].keys())) if rows else ""
    s += (
        "\nPer pass (seconds, first run): "
        + "; ".join(
            f"{'x'.join(map(str, r['shape']))} {r['out']}: " + ", ".join(f"{k} {v:.2f}" for k, v in r["passes"].items())
            for r in res["rows"]
        )
        + "\n"
    )
    if res["views"]:
        s += "\nViews (fvr.render, View(30, 20, 0), median of 3 after one warm-up render; first = the warm-up):\n\n"
        vr = [
            {
                "volume": "x".join(map(str, SIZES.get(v["key"], QUICK.get(v["key"]))[0])),
                "size": v["size"],
                "image": "x".join(map(str, v["shape"])),
                "view": v["view"],
                "ms": v["ms"],
                "first ms": v["first_ms"],
                "FFT grid": "x".join(map(str, v["fft_shape"])),
                "samples": v["samples"],
                "taps": v["taps"],
            }
            for v in res["views"]
        ]
        s += common.md_table(vr, list(vr[0].keys()))
    return s


if __name__ == "__main__":
    main()
